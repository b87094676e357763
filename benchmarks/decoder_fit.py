"""Can the spatial broadcast decoder draw PushT frames at all? Fit it to real frames from free latents.

    python benchmarks/decoder_fit.py --data data/sim_cpu [--preset tiny] [--steps 800] [--frames 64]

An auto-decoder probe, no encoder: every frame gets its own learnable slot vectors, and the decoder
is trained to reproduce the frames (plain MSE, Adam). A decoder that cannot get below the error of
the static background here cannot decompose anything when an encoder has to feed it either. Runs the
decoder before 2026-12-13 (sigmoid colours, no position map, no GroupNorm) beside the current one,
same seed and frames; writes decoder_fit.json / .md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from hclsm.config import HCLSMConfig  # noqa: E402
from hclsm.data.clips import PushTClips  # noqa: E402
from hclsm.world_model.decoder import BroadcastDecoder  # noqa: E402

DECODERS = {
    "before 2026-12-13 (sigmoid)": dict(dec_rgb="sigmoid", dec_pos_map=False, dec_norm=False),
    "linear colours": dict(dec_pos_map=False, dec_norm=False),
    "current (linear + position map + GroupNorm)": dict(),
}


def fit(cfg: HCLSMConfig, frames: torch.Tensor, steps: int, lr: float, batch: int, seed: int = 0) -> list[float]:
    """MSE every steps // 4 steps of fitting BroadcastDecoder + per-frame latents to frames (F, 3, 96, 96)."""
    torch.manual_seed(seed)
    dec = BroadcastDecoder(cfg)
    z = torch.nn.Parameter(torch.randn(len(frames), cfg.n_slots, cfg.d_slot) * 0.5)
    opt = torch.optim.Adam([*dec.parameters(), z], lr=lr)
    gen = torch.Generator().manual_seed(seed)
    curve = []
    for step in range(steps + 1):
        idx = torch.randint(0, len(frames), (batch,), generator=gen)
        loss = ((dec(z[idx], torch.ones(batch, cfg.n_slots))[0] - frames[idx]) ** 2).mean()
        if step % max(1, steps // 4) == 0:
            curve.append(float(loss))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return curve


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--steps", type=int, default=800)
    p.add_argument("--frames", type=int, default=64)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    torch.set_flush_denormal(True)
    clips = PushTClips.open(args.data)
    n = len(clips.frames)
    rows = np.linspace(0, n - 1, args.frames).astype(int)
    frames = torch.from_numpy(np.stack([np.asarray(clips.frames[r]) for r in rows])).permute(0, 3, 1, 2).float() / 255
    background = float(((frames.median(0).values[None] - frames) ** 2).mean())
    white = float(((1.0 - frames) ** 2).mean())
    res = {"data": args.data, "preset": args.preset, "steps": args.steps, "frames": args.frames, "lr": args.lr,
           "mse_median_frame": background, "mse_all_white": white, "decoders": {}}
    checkpoints = [i * max(1, args.steps // 4) for i in range(5)]
    md = [f"Decoder fit from free per-frame latents: {args.frames} frames of {args.data}, preset {args.preset}, "
          f"Adam lr {args.lr}, batch {args.batch}. Reference MSE: all-white image {white:.5f}, the median "
          f"(static-scene) frame {background:.5f}.", "",
          "| decoder | " + " | ".join(f"MSE at step {s}" for s in checkpoints) + " |",
          "|---|" + "---|" * len(checkpoints)]
    for name, over in DECODERS.items():
        curve = fit(HCLSMConfig.preset(args.preset, **over), frames, args.steps, args.lr, args.batch)
        res["decoders"][name] = {"overrides": over, "mse": curve}
        md.append(f"| {name} | " + " | ".join(f"{v:.5f}" for v in curve) + " |")
        print(name, [round(v, 5) for v in curve], flush=True)
    write_result("decoder_fit", res, "\n".join(md), Path(args.out) if args.out else None)


if __name__ == "__main__":
    main()
