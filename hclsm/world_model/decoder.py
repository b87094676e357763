"""Layer 2b: spatial broadcast decoder. Each slot paints RGB + an alpha logit; alphas are softmaxed
over slots with log p_alive added, so dead slots paint nothing."""

from __future__ import annotations

import torch
from torch import nn

from hclsm.config import HCLSMConfig


class BroadcastDecoder(nn.Module):
    """slots (B, N, d), alive (B, N) -> image (B, 3, 96, 96), masks (B, N, 96, 96), rgb (B, N, 3, 96, 96)."""

    def __init__(self, cfg: HCLSMConfig):
        super().__init__()
        c, self.grid = cfg.dec_channels, cfg.image_size // 8
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, self.grid), torch.linspace(-1, 1, self.grid), indexing="ij")
        self.register_buffer("coords", torch.stack([xs, ys])[None], persistent=False)
        self.inp = nn.Conv2d(cfg.d_slot + 2, c, 1)
        up = []
        for _ in range(2):  # 12 -> 24 -> 48 with c channels; the last x2 goes straight to RGB + alpha
            up += [nn.ConvTranspose2d(c, c, 4, 2, 1), nn.GELU(), nn.Conv2d(c, c, 3, padding=1), nn.GELU()]
        self.up = nn.Sequential(*up)
        self.out = nn.ConvTranspose2d(c, 4, 4, 2, 1)  # 48 -> 96: no c-channel layer at full resolution (cost)

    def forward(self, slots: torch.Tensor, alive: torch.Tensor):
        B, N, d = slots.shape
        g = self.grid
        z = slots.reshape(B * N, d, 1, 1).expand(-1, -1, g, g)
        h = self.inp(torch.cat([z, self.coords.expand(B * N, -1, -1, -1).to(z.dtype)], 1))
        o = self.out(self.up(torch.nn.functional.gelu(h))).float()
        H = o.shape[-1]
        o = o.reshape(B, N, 4, H, H)
        rgb = torch.sigmoid(o[:, :, :3])
        logit = o[:, :, 3] + torch.log(alive.float().clamp_min(1e-4))[..., None, None]
        masks = logit.softmax(dim=1)
        image = (masks[:, :, None] * rgb).sum(1)
        return image, masks, rgb
