"""Train the state reader (hclsm.world_model.state_reader) on a dataset's frames and simulator labels.

    python -m hclsm.training.fit_reader --data data/sim_cpu data/sim_blocks --val-data data/val20 --out checkpoints/state_reader.pt
    python -m hclsm.training.fit_reader --init checkpoints/state_reader.pt --data D1 D2 --out runs/reader.pt   # fine-tune

Targets: the agent position (`observation.state`) and the block pose (`observation.environment_state`)
of every frame, from one or more datasets. Without --val-data a tenth of each one's episodes is held out. The output holds the reader,
its config and a `fit` record (data, steps, held-out errors, wall time); a PNG of the held-out errors
along training is written beside it. Nothing is written unless training finishes (temp file + rename).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from hclsm.training.fit_heads import pose_errors
from hclsm.training.minibatch_fit import (
    check_at_least_one,
    evaluated_progress,
    fit_minibatches,
    fit_parser,
    fit_record,
    plot_history,
    train_and_val,
)
from hclsm.world_model.state_reader import (
    StateReader,
    StateReaderConfig,
    load_reader,
    reader_targets,
    save_reader,
)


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
    """`fit_minibatches` on the squared error of all six outputs; on_step(step, loss) after each step."""
    fit_minibatches(reader, len(frames), batch, lambda i: ((reader(frames[i]) - targets[i]) ** 2).mean(),
                    steps, lr, seed, on_step)


def plot_errors(path: Path, history: list[dict]) -> None:
    curves = [("agent_px", "agent (px)", "-o", None), ("block_px", "block (px)", "-o", None),
              ("angle_deg", "block angle (deg)", "-o", None)]
    plot_history(path, history, curves, "state reader, held-out frames", "held-out error")


def main(argv=None) -> dict:
    from hclsm.data.clips import DatasetError
    from hclsm.training.checkpoint import CheckpointError

    p = fit_parser(__doc__.split("\n\n")[0], "checkpoints/state_reader.pt", batch=64, lr=2e-3)
    p.add_argument("--init", metavar="READER", default=None,
                   help="fine-tune this state reader file instead of starting from random weights")
    args = p.parse_args(argv)
    check_at_least_one(args, "steps", "batch", "eval_every")
    t0 = time.time()
    try:
        train_clips, val_clips = train_and_val(args)
        train = [frames_and_targets(c) for c in train_clips]
        val = [frames_and_targets(v) for v in val_clips]
        x, y = torch.cat([f for f, _ in train]), torch.cat([t for _, t in train])
        xv, yv = torch.cat([f for f, _ in val]), torch.cat([t for _, t in val])
    except (DatasetError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    torch.manual_seed(args.seed)
    try:
        reader = load_reader(args.init) if args.init else StateReader(StateReaderConfig())
    except CheckpointError as e:
        raise SystemExit(f"error: --init {args.init}: {e}") from None
    reader.requires_grad_(True)  # a loaded reader comes frozen
    on_step, history, bar = evaluated_progress(
        reader, args.steps, args.eval_every, lambda: reader_errors(reader, xv, yv), "fit_reader",
        lambda h, loss: {"loss": f"{loss:.4f}", "agent": f"{h['agent_px']:.1f}px", "block": f"{h['block_px']:.1f}px",
                         "angle": f"{h['angle_deg']:.1f}deg"})

    fit(reader, x, y, args.steps, args.batch, args.lr, args.seed, on_step)
    bar.close()
    record = fit_record(args, history, t0, train_frames=len(x), val_frames=len(xv))
    if args.init:  # what it was fine-tuned from
        record.update(init=str(args.init), lr=args.lr, previous=reader.fit_record)
    out = Path(args.out)
    save_reader(reader, out, record)
    plot_errors(out.with_suffix(".png"), history)
    h = history[-1]
    print(f"held-out ({len(xv)} frames): agent {h['agent_px']:.1f} px, block {h['block_px']:.1f} px, angle "
          f"{h['angle_deg']:.1f} deg (median {h['angle_deg_median']:.1f}); wrote {out} and {out.with_suffix('.png')} "
          f"in {time.time() - t0:.0f} s")
    return record


if __name__ == "__main__":
    main()
