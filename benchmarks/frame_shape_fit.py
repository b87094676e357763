"""Can a slot's frame draw the T? The block's true mask fit from its true pose, through the decoder's frame features.

    python benchmarks/frame_shape_fit.py --data data/val20 [--frames 600] [--steps 600] [--out runs/frame_shape.json]

The decoder's slot frames (hclsm.world_model.decoder, `dec_slot_frames`) give every pixel its coordinates in a
slot's frame as Fourier features (`slot_frame_features`). Refit on the shipped model's slots with frames (session
48), the decoder still drew the T-shaped block as a round blob, even with the frames taught the block's pose. This
takes the slots out of the question: the frame is the simulator's block pose itself, and the only thing fit is the
map from a pixel's frame features to the block's mask (binary cross-entropy against the simulator's object mask at
96 x 96), once as a 1x1 convolution (what the decoder's frame layers add at full resolution) and once as a per-pixel
MLP (`dec_frame_mlp`). Reports the held-out IoU of each (the last sixth of the frames held out).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hclsm.world_model.decoder import FRAME_FREQS, slot_frame_features  # noqa: E402
from hclsm.world_model.losses import pose_target  # noqa: E402


def block_masks_and_frames(data: str, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """-> the simulator's block masks (n, 96, 96) float and the block poses as slot frames (n, 4) (pre-tanh position,
    heading), of n frames drawn from `data`."""
    from hclsm.data.clips import PushTClips
    from hclsm.envs import pusht_sim

    states = np.asarray(PushTClips.open(data).arrays["env_state"])
    rows = np.random.default_rng(seed).choice(len(states), min(n, len(states)), replace=False)
    masks = torch.tensor(np.stack([pusht_sim.object_masks(states[r]) == pusht_sim.BLOCK for r in rows])).float()
    pose = pose_target(torch.tensor(states[rows]))
    return masks, torch.cat([torch.atanh(pose[:, :2].clamp(-0.999, 0.999)), pose[:, 2:]], 1)


def fit_iou(net: nn.Module, feats: torch.Tensor, masks: torch.Tensor, steps: int, lr: float, train: int) -> dict:
    """Fit `net` (features (B, F, H, W) -> logits (B, 1, H, W)) on the first `train` frames; -> its held-out IoU."""
    opt = torch.optim.Adam(net.parameters(), lr)
    gen = torch.Generator().manual_seed(0)
    t0 = time.time()
    for _ in range(steps):
        i = torch.randint(0, train, (16,), generator=gen)
        loss = nn.functional.binary_cross_entropy_with_logits(net(feats[i])[:, 0], masks[i])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred, true = net(feats[train:])[:, 0] > 0, masks[train:] > 0
    iou = ((pred & true).sum((1, 2)).float() / (pred | true).sum((1, 2)).clamp_min(1).float()).mean()
    return {"held_out_iou": float(iou), "last_loss": float(loss.detach()), "seconds": time.time() - t0}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="dataset with observation.environment_state")
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--width", type=int, default=32, help="the MLP's hidden width")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="JSON file for the results")
    args = p.parse_args(argv)
    for name in ("frames", "steps", "width"):
        if getattr(args, name) < (12 if name == "frames" else 1):
            p.error(f"--{name} {getattr(args, name)}: too small")
    torch.manual_seed(args.seed)
    masks, frames = block_masks_and_frames(args.data, args.frames, args.seed)
    feats = slot_frame_features(frames, masks.shape[-1])
    n_feat, train = feats.shape[1], len(masks) - len(masks) // 6
    w = args.width
    res = {"data": args.data, "frames": len(masks), "held_out": len(masks) - train, "steps": args.steps,
           "frame_freqs": list(FRAME_FREQS), "date": time.strftime("%Y-%m-%d"),
           "linear": fit_iou(nn.Conv2d(n_feat, 1, 1), feats, masks, args.steps, 1e-2, train),
           f"mlp{w}": fit_iou(nn.Sequential(nn.Conv2d(n_feat, w, 1), nn.GELU(), nn.Conv2d(w, w, 1), nn.GELU(),
                                            nn.Conv2d(w, 1, 1)), feats, masks, args.steps, 3e-3, train)}
    for name in ("linear", f"mlp{w}"):
        r = res[name]
        print(f"{name}: held-out IoU of the block's mask {r['held_out_iou']:.3f} ({r['seconds']:.0f} s)")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
