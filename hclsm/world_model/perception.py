"""Layer 1: ViT over 96x96 frames, patch 8 -> 144 tokens (no upsampling to 224)."""

from __future__ import annotations

import torch
from torch import nn

from hclsm.config import HCLSMConfig


def sincos_2d(grid: int, dim: int) -> torch.Tensor:
    """Fixed 2-D sine-cosine position codes (grid*grid, dim): half the channels for x, half for y."""
    q = dim // 4
    freq = 1.0 / (100.0 ** (torch.arange(q) / max(q - 1, 1)))
    ys, xs = torch.meshgrid(torch.arange(grid).float(), torch.arange(grid).float(), indexing="ij")
    parts = [f(c.reshape(-1, 1) * freq) for c in (xs, ys) for f in (torch.sin, torch.cos)]
    pe = torch.cat(parts, 1)
    return torch.nn.functional.pad(pe, (0, dim - pe.shape[1]))


class Perception(nn.Module):
    """frames (B, 3, 96, 96) float in [0, 1] -> tokens (B, 144, d_slot).

    Tokens carry fixed sine-cosine position codes (plus a learned correction) from the start:
    PushT's objects are a few patches wide, and where they are is what slots must encode.
    """

    def __init__(self, cfg: HCLSMConfig):
        super().__init__()
        self.patch = nn.Conv2d(3, cfg.d_model, cfg.patch, cfg.patch)
        self.register_buffer("pos_fixed", sincos_2d(cfg.image_size // cfg.patch, cfg.d_model)[None], persistent=False)
        self.pos = nn.Parameter(torch.randn(1, cfg.n_tokens, cfg.d_model) * 0.02)
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.n_heads, 4 * cfg.d_model, dropout=0.0,
                                           batch_first=True, norm_first=True, activation="gelu")
        self.encoder = nn.TransformerEncoder(layer, cfg.vit_depth, enable_nested_tensor=False)
        self.out = nn.Sequential(nn.LayerNorm(cfg.d_model), nn.Linear(cfg.d_model, cfg.d_slot))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = self.patch(frames * 2.0 - 1.0).flatten(2).transpose(1, 2) + self.pos_fixed + self.pos
        return self.out(self.encoder(x))
