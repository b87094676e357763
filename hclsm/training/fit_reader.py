"""Train the state reader (hclsm.world_model.state_reader) on a dataset's frames and simulator labels.

    python -m hclsm.training.fit_reader --data data/sim_cpu data/sim_blocks --val-data data/val20 --out checkpoints/state_reader.pt

Targets: the agent position (`observation.state`) and the block pose (`observation.environment_state`)
of every frame, from one or more datasets. Without --val-data a tenth of each one's episodes is held out. The output holds the reader,
its config and a `fit` record (data, steps, held-out errors, wall time); a PNG of the held-out errors
along training is written beside it. Nothing is written unless training finishes (temp file + rename).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch

from hclsm.training.fit_heads import pose_errors
from hclsm.world_model.state_reader import StateReader, StateReaderConfig, reader_targets, save_reader


def frames_and_targets(clips) -> tuple[torch.Tensor, torch.Tensor]:
    """All frames of `clips` (F, 3, 96, 96) uint8 and their reader targets (F, 6)."""
    if not clips.has_env_state:
        raise ValueError(f"{clips.root} has no observation.environment_state, where the block pose comes from; "
                         f"use a dataset from `python -m hclsm.data.generate`")
    frames, targets = [], []
    for e in clips.episodes:
        ep = clips.episode(int(e))
        frames.append(torch.from_numpy(np.array(ep["frames"]))  # a copy: the cache is read-only
                      .permute(0, 3, 1, 2))
        targets.append(reader_targets(torch.tensor(ep["state"], dtype=torch.float64), torch.tensor(ep["env_state"])))
    return torch.cat(frames), torch.cat(targets)


@torch.no_grad()
def reader_errors(reader: StateReader, frames: torch.Tensor, targets: torch.Tensor, batch: int = 256) -> dict:
    """Mean agent and block position errors (px) and block angle error (deg, mean and median) over frames."""
    out = torch.cat([reader(frames[i:i + batch]) for i in range(0, len(frames), batch)])
    agent = ((out[:, :2] - targets[:, :2]) * 256.0).norm(dim=-1)
    block, ang = pose_errors(out[:, 2:], targets[:, 2:])  # the block part has pose_target's layout
    return {"agent_px": agent.mean().item(), "block_px": block.mean().item(), "angle_deg": ang.mean().item(),
            "angle_deg_median": ang.median().item()}


def fit(reader: StateReader, frames: torch.Tensor, targets: torch.Tensor, steps: int, batch: int = 64,
        lr: float = 2e-3, seed: int = 0, on_step=None) -> None:
    """AdamW (linear warm-up over 5% of the steps, then cosine decay) on the squared error of all six outputs;
    on_step(step, loss) after each step."""
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(reader.parameters(), lr, weight_decay=1e-4)
    warm = max(1, steps // 20)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warm) * 0.5 * (1.0 + math.cos(math.pi * s / steps)))
    reader.train(True)
    for step in range(steps):
        i = torch.randint(len(frames), (batch,), generator=g)
        loss = ((reader(frames[i]) - targets[i]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if on_step:
            on_step(step, loss.item())
    reader.train(False)


def plot_history(path: Path, history: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    steps = [h["step"] for h in history]
    for key, label in (("agent_px", "agent (px)"), ("block_px", "block (px)"), ("angle_deg", "block angle (deg)")):
        ax.plot(steps, [h[key] for h in history], marker="o", label=label)
    ax.set_xlabel("step")
    ax.set_ylabel("held-out error")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title("state reader, held-out frames")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> dict:
    from tqdm import tqdm

    from hclsm.data.clips import DatasetError, PushTClips

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, nargs="+",
                   help="datasets with observation.environment_state (the block labels)")
    p.add_argument("--val-data", default=None, help="held-out dataset (default: a tenth of --data's episodes)")
    p.add_argument("--out", required=True, help="reader file to write (e.g. checkpoints/state_reader.pt)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.steps < 1 or args.batch < 1 or args.eval_every < 1:
        raise SystemExit(f"error: --steps, --batch and --eval-every must be >= 1 (got {args.steps}, {args.batch}, "
                         f"{args.eval_every})")
    t0 = time.time()
    try:
        parts = [PushTClips.open(d) for d in args.data]
        if args.val_data:
            pairs = [(c, None) for c in parts] + [(None, PushTClips.open(args.val_data))]
        else:
            pairs = [c.split(0.1, seed=0) for c in parts]
        train = [frames_and_targets(c) for c, _ in pairs if c is not None]
        val = [frames_and_targets(v) for _, v in pairs if v is not None]
        x, y = torch.cat([f for f, _ in train]), torch.cat([t for _, t in train])
        xv, yv = torch.cat([f for f, _ in val]), torch.cat([t for _, t in val])
    except (DatasetError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    torch.manual_seed(args.seed)
    reader = StateReader(StateReaderConfig())
    history = [{"step": 0, **reader_errors(reader, xv, yv)}]
    bar = tqdm(total=args.steps, desc="fit_reader", unit="step")

    def on_step(step, loss):
        bar.update(1)
        if (step + 1) % args.eval_every == 0 or step + 1 == args.steps:
            history.append({"step": step + 1, **reader_errors(reader, xv, yv)})
            reader.train(True)
            h = history[-1]
            bar.set_postfix(loss=f"{loss:.4f}", agent=f"{h['agent_px']:.1f}px", block=f"{h['block_px']:.1f}px",
                            angle=f"{h['angle_deg']:.1f}deg")

    fit(reader, x, y, args.steps, args.batch, args.lr, args.seed, on_step)
    bar.close()
    record = {"data": [str(d) for d in args.data], "val_data": str(args.val_data or "10% of each --data's episodes"),
              "train_frames": len(x), "val_frames": len(xv), "steps": args.steps, "batch": args.batch,
              "seed": args.seed, "held_out": history[-1], "history": history, "wall_s": time.time() - t0,
              "date": time.strftime("%Y-%m-%d")}
    out = Path(args.out)
    save_reader(reader, out, record)
    plot_history(out.with_suffix(".png"), history)
    h = history[-1]
    print(f"held-out ({len(xv)} frames): agent {h['agent_px']:.1f} px, block {h['block_px']:.1f} px, angle "
          f"{h['angle_deg']:.1f} deg (median {h['angle_deg_median']:.1f}); wrote {out} and {out.with_suffix('.png')} "
          f"in {time.time() - t0:.0f} s")
    return record


if __name__ == "__main__":
    main()
