"""Layer 2b: spatial broadcast decoder. Each slot paints RGB + an alpha logit; alphas are softmaxed
over slots with log p_alive added, so dead slots paint nothing.

Colours are linear (`dec_rgb="linear"`), not a sigmoid: PushT frames are ~97% pure white, and a
sigmoid can only reach 1.0 with an infinite logit. Chasing it drove the shared output bias up until
the sigmoid saturated at the goal, block and agent pixels too, and their gradients vanished. Fitted
to 64 real frames from free latents (`python benchmarks/decoder_fit.py --data data/sim_cpu`, tiny
preset, CPU, 2026-12-13), the sigmoid decoder stayed at the all-white error (0.0083 MSE after 800
steps; all-white 0.0080), linear colours reached 0.0045, and linear colours + a learned position map
(`dec_pos_map`, the static scene without going through coords) + GroupNorm in the upsampling stack
(`dec_norm`) 0.0015. That stall is why earlier models never decomposed.

Slot frames (`dec_slot_frames`): the broadcast adds a slot's code to a map of *image* coordinates, so a slot can
only turn its shape by what the convolutions make of that sum, and the shipped decoder drew the T-shaped block as a
round blob in every frame (session 47's slot-mask figures), which kept FG-ARI at 0.83. With the option each slot
also emits a frame, a position and a heading, and every stage (the 12 x 12 broadcast, each upsampling, the 96 x 96
output) adds a 1x1 convolution of Fourier features of the pixels' coordinates *in that frame*: a shape drawn in the
slot's frame turns with its heading. The new layers start at zero, so a decoder given the option starts as the
one it was loaded from (hclsm.training.fit_decoder refits it on a trained model's frozen slots). Refit so on the
shipped model's slots (H100, session 48) it reconstructed as well as the plain decoder refit beside it and still drew
the block as a blob (FG-ARI 0.809 against 0.804 on val20), and still so with the frames taught the block's recorded
pose while fitting (0.816; the shipped decoder 0.826).

Why (session 49): at full resolution the frames entered only through a 1x1 convolution, linear in their Fourier
features, which are too smooth for the T's 5.6 px arms (fit to the block's true mask from its true pose: held-out
IoU 0.100, against 0.898 for a per-pixel MLP on the same features, `benchmarks/frame_shape_fit.py`), and the frames
were read from the slots by a linear map (taught the pose, their held-out pose loss stopped at 0.061 in session 48;
0.046 read by an MLP). `dec_frame_mlp` adds both: a
per-pixel MLP on [frame features; the slot's code] whose RGB + alpha add to the output, and an MLP frame readout.
Refit so on the shipped slots with the frames taught the pose (H100, session 49), FG-ARI rose to 0.833 / 0.784 on
val20 / val20b (0.826 / 0.759 before) and, on slots tracked along 16-frame windows, to 0.845 / 0.820 (0.771 / 0.763);
fit on for 2,000 more steps (session 50), to 0.838 / 0.790 and 0.861 / 0.845. Pretraining can have both from the
start, the frames taught the block's pose beside the slots (`HCLSMConfig.w_frame_pose`, session 51).
"""

from __future__ import annotations

import torch
from torch import nn

from hclsm.config import HCLSMConfig

FRAME_FREQS = (1.0, 2.0, 4.0, 8.0)  # x pi, over coordinates in [-1, 1] per image side: periods of 96 to 12 pixels


def slot_frame_features(frames: torch.Tensor, side: int) -> torch.Tensor:
    """frames (M, 4): position (2, tanh'd to the image's [-1, 1]) and heading (2, normalised) -> (M, 2 + 4F, side,
    side): each cell's coordinates (u, v) in the frame (u along the heading), their sines and cosines at FRAME_FREQS."""
    lin = torch.linspace(-1, 1, side, device=frames.device, dtype=torch.float32)
    pos = torch.tanh(frames[:, :2].float())
    head = torch.nn.functional.normalize(frames[:, 2:4].float(), dim=1, eps=1e-6)
    dx = lin[None, None, :] - pos[:, 0, None, None]  # (M, 1, side): x varies along columns
    dy = lin[None, :, None] - pos[:, 1, None, None]  # (M, side, 1)
    cos, sin = head[:, 0, None, None], head[:, 1, None, None]
    uv = torch.stack([cos * dx + sin * dy, cos * dy - sin * dx], 1)  # (M, 2, side, side)
    f = torch.tensor(FRAME_FREQS, device=frames.device)[None, None, :, None, None] * torch.pi
    angles = (uv[:, :, None] * f).flatten(1, 2)
    return torch.cat([uv, angles.sin(), angles.cos()], 1)


class BroadcastDecoder(nn.Module):
    """slots (B, N, d), alive (B, N) -> image (B, 3, 96, 96), masks (B, N, 96, 96), rgb (B, N, 3, 96, 96)."""

    def __init__(self, cfg: HCLSMConfig):
        super().__init__()
        c, self.grid = cfg.dec_channels, cfg.dec_grid
        ups = cfg.image_size // cfg.dec_grid
        if cfg.dec_grid * ups != cfg.image_size or ups < 2 or ups & (ups - 1):
            raise ValueError(f"dec_grid {cfg.dec_grid} must divide image_size {cfg.image_size} by a power of two >= 2 "
                             f"(e.g. 12, 24 or 48)")
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, self.grid), torch.linspace(-1, 1, self.grid), indexing="ij")
        self.register_buffer("coords", torch.stack([xs, ys])[None], persistent=False)
        # the 1x1 conv over [slot; coords] at every cell, split: a per-slot linear term plus a shared map
        self.slot_in = nn.Linear(cfg.d_slot, c)
        self.coord_in = nn.Conv2d(2, c, 1, bias=False)
        self.pos_map = nn.Parameter(torch.zeros(1, c, self.grid, self.grid)) if cfg.dec_pos_map else None
        self.linear_rgb = cfg.dec_rgb == "linear"
        up = []
        for _ in range(ups.bit_length() - 2):  # e.g. 12 -> 24 -> 48; the last x2 goes straight to RGB + alpha
            for layer in (nn.ConvTranspose2d(c, c, 4, 2, 1), nn.Conv2d(c, c, 3, padding=1)):
                # (no placeholder module without dec_norm: older checkpoints' layer indices stay valid)
                up += [layer, nn.GroupNorm(4, c), nn.GELU()] if cfg.dec_norm else [layer, nn.GELU()]
        self.up = nn.Sequential(*up)
        self.stages = ups.bit_length() - 2
        self.out = nn.ConvTranspose2d(c, 4, 4, 2, 1)  # 48 -> 96: no c-channel layer at full resolution (cost)
        self.frame = self.frame_in = None
        if cfg.dec_slot_frames:
            n_feat = 2 + 4 * len(FRAME_FREQS)
            # with the per-pixel MLP the frame is read by an MLP too: taught the block's pose, a linear readout's
            # held-out pose loss stopped at 0.061 (session 48), an MLP's at 0.046 (session 49)
            self.frame = (nn.Sequential(nn.Linear(cfg.d_slot, 2 * cfg.dec_frame_mlp), nn.GELU(),
                                        nn.Linear(2 * cfg.dec_frame_mlp, 4))
                          if cfg.dec_frame_mlp else nn.Linear(cfg.d_slot, 4))
            # one per stage: the broadcast, each upsampling, and the output (4 channels: RGB + alpha)
            self.frame_in = nn.ModuleList([nn.Conv2d(n_feat, c, 1) for _ in range(self.stages + 1)]
                                          + [nn.Conv2d(n_feat, 4, 1)])
            for conv in self.frame_in:  # zero: the decoder starts as it was without frames
                nn.init.zeros_(conv.weight)
                nn.init.zeros_(conv.bias)
        self.frame_mlp = None
        if cfg.dec_frame_mlp:
            w = cfg.dec_frame_mlp
            self.frame_mlp_slot = nn.Linear(cfg.d_slot, w)  # the slot's code picks its shape: a bias per slot
            self.frame_mlp = nn.Sequential(nn.Conv2d(2 + 4 * len(FRAME_FREQS), w, 1), nn.Conv2d(w, w, 1),
                                           nn.Conv2d(w, 4, 1))
            nn.init.zeros_(self.frame_mlp[-1].weight)  # zero: it starts adding nothing
            nn.init.zeros_(self.frame_mlp[-1].bias)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # checkpoints from before the split held one 1x1 conv `inp` over [slot; coords]
        w = state_dict.pop(prefix + "inp.weight", None)
        if w is not None:
            d = w.shape[1] - 2
            state_dict[prefix + "slot_in.weight"] = w[:, :d, 0, 0]
            state_dict[prefix + "slot_in.bias"] = state_dict.pop(prefix + "inp.bias")
            state_dict[prefix + "coord_in.weight"] = w[:, d:]
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, slots: torch.Tensor, alive: torch.Tensor):
        B, N, d = slots.shape
        pos = self.coord_in(self.coords.to(slots.dtype))
        if self.pos_map is not None:
            pos = pos + self.pos_map.to(slots.dtype)
        s = slots.reshape(B * N, d)
        h = self.slot_in(s)[:, :, None, None] + pos  # (B*N, c, g, g)
        if self.frame is None:
            o = self.out(self.up(torch.nn.functional.gelu(h))).float()
        else:
            frames = self.frame(s)

            def framed(x, conv):  # x plus a 1x1 convolution of its cells' coordinates in each slot's frame
                return x + conv(slot_frame_features(frames, x.shape[-1]).to(x.dtype))

            h = torch.nn.functional.gelu(framed(h, self.frame_in[0]))
            per = len(self.up) // max(self.stages, 1)  # layers a stage (no stage where dec_grid is half the image)
            for k in range(self.stages):  # each stage: transposed conv (x2), then the frame, then the rest
                stage = self.up[k * per:(k + 1) * per]
                h = stage[1:](framed(stage[0](h), self.frame_in[k + 1]))
            o = self.out(h)
            feats = slot_frame_features(frames, o.shape[-1]).to(o.dtype)  # the output's, shared with the frame MLP
            o = o + self.frame_in[-1](feats)
            if self.frame_mlp is not None:  # per pixel: [frame features; slot code] -> GELU MLP -> RGB + alpha
                first, mid, last = self.frame_mlp
                x = torch.nn.functional.gelu(first(feats) + self.frame_mlp_slot(s)[:, :, None, None])
                o = o + last(torch.nn.functional.gelu(mid(x)))
            o = o.float()
        H = o.shape[-1]
        o = o.reshape(B, N, 4, H, H)
        rgb = o[:, :, :3] + 0.5 if self.linear_rgb else torch.sigmoid(o[:, :, :3])
        logit = o[:, :, 3] + torch.log(alive.float().clamp_min(1e-4))[..., None, None]
        masks = logit.softmax(dim=1)
        image = (masks[:, :, None] * rgb).sum(1)
        return image, masks, rgb


def to_uint8(images: torch.Tensor) -> torch.Tensor:
    """(..., H, W) float images in linear colours -> uint8, clamped to [0, 1] first: how the dream env shows them."""
    return (images.clamp(0, 1) * 255).round().to(torch.uint8)
