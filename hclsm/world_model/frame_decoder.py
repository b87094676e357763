"""A fast frame decoder for the dream env's pixels: slots (B, N, d) + alive (B, N) -> image (B, 3, 96, 96),
distilled from the world model's broadcast decoder (hclsm.world_model.decoder, what `model.render` runs).

Why a second decoder: the broadcast decoder paints every slot at every resolution up to 96 x 96, 93 M
multiply-adds a slot and 560 M a frame for the small preset's 6 slots. That took 19-31 ms on one core of
this project's CPU (2026-12-19), where gym_pusht steps its physics and renders a frame in about 4 ms, so the
single dream env with pixels ran 6x slower than gym_pusht's. This decoder does the per-slot part at the
12 x 12 grid only and composites there, in feature space (a softmax over slots of an alpha logit plus
log p_alive, as the broadcast decoder composites colours, so dead slots add nothing), then upsamples the one
composite map to 96 x 96: about 55 M multiply-adds a frame in session 22's layout, about 24 M in the lite one
(FrameDecoderConfig; 0.89 against 1.37 ms a frame on one core here, benchmarks/frame_decoder_speed.py, 2026-12-20),
about 14 M in the patch one, shipped since session 30 (1.09 against lite's 1.71 ms in one run on a slower day,
2026-12-22), which paints each 4 x 4 pixel patch from the 24 x 24 map. It draws no per-slot masks; the decomposition
figures and FG-ARI keep the broadcast decoder. Trained by `python -m hclsm.training.fit_frame_decoder` to
reproduce the broadcast decoder's images on posterior and imagined slots.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

FORMAT = "hclsm-frame-decoder-v1"
DEFAULT_FRAME_DECODER = Path(__file__).resolve().parents[2] / "checkpoints" / "frame_decoder.pt"


@dataclass
class FrameDecoderConfig:
    d_slot: int = 128  # the world model's slot width (HCLSMConfig.d_slot)
    slot_channels: int = 64  # per-slot features at the grid
    channels: int = 32  # the composite map and the shared upsampler
    grid: int = 12  # 96 / 2^3: three x2 upsamplings to the image
    # The cheaper "lite" layout (session 25): a pointwise per-slot stage (slot_kernel 1, not a 3x3 convolution) and a
    # sub-pixel last layer (a 1x1 convolution to 2 x 2 x 3 colours per 48 x 48 cell, then PixelShuffle) in place of
    # the transposed convolution to 96 x 96, which was the slowest layer on a CPU. The defaults are the session-22
    # layout, which files saved without these fields hold.
    slot_kernel: int = 3
    subpixel_out: bool = False
    # The "patch" layout (session 30): the sub-pixel last layer upscales x4 from the 24 x 24 map (4 x 4 x 3 colours per
    # cell), with no 48 x 48 stage, whose transposed convolution was 40% of the lite layout's multiply-adds.
    subpixel_scale: int = 2


class FrameDecoder(nn.Module):
    """slots (B, N, d), alive (B, N) -> image (B, 3, 96, 96), linear colours around 0.5 (as the broadcast
    decoder's `dec_rgb="linear"`); clamp to [0, 1] for display. Invariant to the order of the slots."""

    def __init__(self, cfg: FrameDecoderConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or FrameDecoderConfig()
        cs, c, g = cfg.slot_channels, cfg.channels, cfg.grid
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, g), torch.linspace(-1, 1, g), indexing="ij")
        self.register_buffer("coords", torch.stack([xs, ys])[None], persistent=False)
        self.slot_in = nn.Linear(cfg.d_slot, cs)
        self.coord_in = nn.Conv2d(2, cs, 1)
        self.pos_map = nn.Parameter(torch.zeros(1, cs, g, g))
        # per slot: its features at each cell and one alpha logit (the last channel)
        if cfg.slot_kernel not in (1, 3):
            raise ValueError(f"slot_kernel must be 1 or 3, got {cfg.slot_kernel}")
        k = cfg.slot_kernel
        self.per_slot = nn.Sequential(nn.GELU(), nn.Conv2d(cs, cs, k, padding=k // 2), nn.GELU(),
                                      nn.Conv2d(cs, c + 1, 1))
        if cfg.subpixel_scale not in (2, 4) or (cfg.subpixel_scale == 4 and not cfg.subpixel_out):
            raise ValueError(f"subpixel_scale must be 2, or 4 with subpixel_out=True; got {cfg.subpixel_scale} "
                             f"(subpixel_out={cfg.subpixel_out})")
        # straight to RGB at the last map: no c-channel layer at full size. Built first, as before the patch layout,
        # so a seed gives the lite and v1 layouts the weights it gave them then
        r = cfg.subpixel_scale
        out = [nn.Conv2d(c, 3 * r * r, 1), nn.PixelShuffle(r)] if cfg.subpixel_out else [nn.ConvTranspose2d(c, 3, 4, 2, 1)]
        up = [nn.ConvTranspose2d(c, c, 4, 2, 1), nn.GroupNorm(4, c), nn.GELU(),  # 12 -> 24
              nn.Conv2d(c, c, 3, padding=1), nn.GroupNorm(4, c), nn.GELU()]
        if r == 2:
            up += [nn.ConvTranspose2d(c, c, 4, 2, 1), nn.GroupNorm(4, c), nn.GELU()]  # 24 -> 48
        self.up = nn.Sequential(*up, *out)

    def forward(self, slots: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
        if slots.dim() != 3 or slots.shape[-1] != self.cfg.d_slot or tuple(alive.shape) != tuple(slots.shape[:2]):
            raise ValueError(f"slots must be (B, N, {self.cfg.d_slot}) and alive (B, N); got {tuple(slots.shape)} "
                             f"and {tuple(alive.shape)}")
        B, N, d = slots.shape
        c, g = self.cfg.channels, self.cfg.grid
        pos = self.coord_in(self.coords.to(slots.dtype)) + self.pos_map.to(slots.dtype)
        f = self.per_slot(self.slot_in(slots.reshape(B * N, d))[:, :, None, None] + pos).reshape(B, N, c + 1, g, g)
        w = (f[:, :, c] + torch.log(alive.to(f.dtype).clamp_min(1e-4))[..., None, None]).softmax(1)  # (B, N, g, g)
        return self.up((w[:, :, None] * f[:, :, :c]).sum(1)) + 0.5


def save_frame_decoder(decoder: FrameDecoder, path: str | Path, record: dict) -> None:
    from hclsm.training.checkpoint import save_fitted  # temp file, then rename

    save_fitted(decoder, path, FORMAT, record, half=True)


def load_frame_decoder(path: str | Path | None = None, device: str | torch.device = "cpu") -> FrameDecoder:
    """The decoder a `fit_frame_decoder` file holds (default: the shipped checkpoints/frame_decoder.pt), in eval mode."""
    from hclsm.training.checkpoint import load_fitted

    return load_fitted(path or DEFAULT_FRAME_DECODER, FORMAT, "frame decoder",
                       "train one with `python -m hclsm.training.fit_frame_decoder`",
                       lambda **cfg: FrameDecoder(FrameDecoderConfig(**cfg)), device,
                       "; an HCLSM checkpoint goes to --checkpoint")
