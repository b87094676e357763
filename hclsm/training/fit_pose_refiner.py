"""Train the pose refiner (hclsm.world_model.pose_refiner) on a dataset's frames and recorded block poses.

    python -m hclsm.training.fit_pose_refiner --data data/sim_cpu data/sim_blocks --val-data data/val20 --out checkpoints/pose_refiner.pt

Each training example is a frame, its recorded block pose (`observation.environment_state`) and a guess
drawn around that pose, at a scale drawn log-uniformly from --noise-px (position, per axis) and
--noise-deg (angle), so the refiner learns both the first, large correction and the last, small ones.
The loss is the Huber error of the predicted correction (`correction_target`).

Held out: the state reader's (--reader, default the shipped one) block errors on the --val-data frames, and
those after 1, 2 and 3 refinement steps from its reading: that is how the planners use it. They go into
the file's `fit` record, and a PNG of them along training beside the file. Nothing is written unless
training finishes (temp file + rename).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from hclsm.geometry import wrap_angle
from hclsm.training.fit_reader import frames_and_targets
from hclsm.training.minibatch_fit import (
    check_at_least_one,
    evaluated_progress,
    fit_minibatches,
    fit_parser,
    fit_record,
    plot_history,
    train_and_val,
)
from hclsm.world_model.pose_refiner import (
    PoseRefiner,
    PoseRefinerConfig,
    correction_target,
    save_pose_refiner,
)

EVAL_ITERATIONS = (1, 2, 3)


def frames_and_poses(clips) -> tuple[torch.Tensor, torch.Tensor]:
    """All frames of `clips` (F, 3, 96, 96) uint8 and their block poses (F, 3) px/rad."""
    frames, targets = frames_and_targets(clips)
    xy = (targets[:, 2:4].double() + 1.0) * 256.0
    return frames, torch.cat([xy, torch.atan2(targets[:, 5], targets[:, 4]).double()[:, None]], -1).float()


def perturbed(pose: torch.Tensor, noise_px: tuple[float, float], noise_deg: tuple[float, float],
              g: torch.Generator | None = None) -> torch.Tensor:
    """pose (B, 3) px/rad -> guesses around it: Gaussian offsets whose scale is log-uniform in the ranges."""
    B = pose.shape[0]

    def scale(lo, hi):
        u = torch.rand(B, 1, generator=g)
        return torch.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))

    d_xy = torch.randn(B, 2, generator=g) * scale(*noise_px)
    d_ang = torch.randn(B, 1, generator=g) * torch.deg2rad(scale(*noise_deg))
    return pose + torch.cat([d_xy, d_ang], -1)


def pose_errors_px_deg(pred: torch.Tensor, true: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 3) px/rad poses -> per-pose position error (px) and wrapped angle error (deg)."""
    return (pred[:, :2] - true[:, :2]).norm(dim=-1), torch.rad2deg(wrap_angle(pred[:, 2] - true[:, 2])).abs()


@torch.no_grad()
def refined_errors(refiner: PoseRefiner, frames: torch.Tensor, poses: torch.Tensor, guesses: torch.Tensor,
                   batch: int = 256) -> dict:
    """Block errors of `guesses` (F, 3) and after each of EVAL_ITERATIONS refinement steps from them:
    {"block_px_0": ..., "angle_deg_0": ..., "angle_deg_median_0": ..., "block_px_1": ...}."""
    out, g = {}, guesses.clone()
    for it in range(max(EVAL_ITERATIONS) + 1):
        if it > 0:
            g = torch.cat([refiner.step(frames[i:i + batch], g[i:i + batch]) for i in range(0, len(g), batch)])
        if it == 0 or it in EVAL_ITERATIONS:
            px, deg = pose_errors_px_deg(g, poses)
            out |= {f"block_px_{it}": px.mean().item(), f"block_px_median_{it}": px.median().item(),
                    f"angle_deg_{it}": deg.mean().item(), f"angle_deg_median_{it}": deg.median().item()}
    return out


def fit(refiner: PoseRefiner, frames: torch.Tensor, poses: torch.Tensor, steps: int, batch: int, lr: float,
        noise_px: tuple[float, float], noise_deg: tuple[float, float], seed: int = 0, on_step=None) -> None:
    """`fit_minibatches` on the Huber error of the correction from guesses drawn by `perturbed`."""
    g = torch.Generator().manual_seed(seed + 1)

    def loss_of(i):
        guess = perturbed(poses[i], noise_px, noise_deg, g)
        return F.smooth_l1_loss(refiner(frames[i], guess), correction_target(guess, poses[i]), beta=0.1)

    fit_minibatches(refiner, len(frames), batch, loss_of, steps, lr, seed, on_step)


def plot_errors(path: Path, history: list[dict]) -> None:
    """Mean and median errors after the last of EVAL_ITERATIONS steps, each beside the reader's own (dashed). The
    means carry the few frames whose T has left the table, which the reader misreads by tens of degrees."""
    k = EVAL_ITERATIONS[-1]
    curves = [(f"{q}_{k}", f"{name}, {k} steps", fmt, f"{q}_0")
              for q, name, fmt in (("block_px", "position mean (px)", "-o"), ("block_px_median", "position median (px)", "-^"),
                                   ("angle_deg", "angle mean (deg)", "-s"), ("angle_deg_median", "angle median (deg)", "-v"))]
    plot_history(path, history, curves, "pose refiner from the state reader's reading, held-out frames",
                 "held-out error", baseline_label="the reader alone")


def pair(text: str) -> tuple[float, float]:
    lo, hi = (float(v) for v in text.split(","))
    if not (0 < lo <= hi and math.isfinite(hi)):
        raise ValueError
    return lo, hi


def main(argv=None) -> dict:
    import argparse

    from hclsm.data.clips import DatasetError
    from hclsm.training.checkpoint import CheckpointError
    from hclsm.world_model.state_reader import load_reader

    p = fit_parser(__doc__.split("\n\n")[0], "checkpoints/pose_refiner.pt", batch=64, lr=1e-3)

    def range_arg(what):
        def parse(text):
            try:
                return pair(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"{text!r} is not LOW,HIGH with 0 < LOW <= HIGH ({what})") from None
        return parse

    p.add_argument("--noise-px", type=range_arg("px"), default=(0.5, 15.0), help="guess offset scale range, px")
    p.add_argument("--noise-deg", type=range_arg("deg"), default=(0.5, 15.0), help="guess angle scale range, deg")
    p.add_argument("--reader", default=None, help="state reader whose readings seed the held-out refinement "
                                                   "(default: the shipped checkpoints/state_reader.pt)")
    args = p.parse_args(argv)
    check_at_least_one(args, "steps", "batch", "eval_every")
    t0 = time.time()
    try:
        reader = load_reader(args.reader)
        train_clips, val_clips = train_and_val(args)
        train = [frames_and_poses(c) for c in train_clips]
        val = [frames_and_poses(v) for v in val_clips]
    except (DatasetError, ValueError, CheckpointError) as e:
        raise SystemExit(f"error: {e}") from None
    x, y = torch.cat([f for f, _ in train]), torch.cat([t for _, t in train])
    xv, yv = torch.cat([f for f, _ in val]), torch.cat([t for _, t in val])
    with torch.no_grad():
        guesses = torch.cat([reader.read(xv[i:i + 256])[1] for i in range(0, len(xv), 256)])
    torch.manual_seed(args.seed)
    refiner = PoseRefiner(PoseRefinerConfig())
    last = EVAL_ITERATIONS[-1]
    on_step, history, bar = evaluated_progress(
        refiner, args.steps, args.eval_every, lambda: refined_errors(refiner, xv, yv, guesses), "fit_pose_refiner",
        lambda h, loss: {"loss": f"{loss:.4f}", "px": f"{h['block_px_0']:.2f}->{h[f'block_px_{last}']:.2f}",
                         "deg": f"{h['angle_deg_0']:.2f}->{h[f'angle_deg_{last}']:.2f}"})
    fit(refiner, x, y, args.steps, args.batch, args.lr, args.noise_px, args.noise_deg, args.seed, on_step)
    bar.close()
    record = fit_record(args, history, t0, reader=str(args.reader or "shipped"), train_frames=len(x),
                        val_frames=len(xv), lr=args.lr, noise_px=args.noise_px, noise_deg=args.noise_deg)
    out = Path(args.out)
    save_pose_refiner(refiner, out, record)
    plot_errors(out.with_suffix(".png"), history)
    h = history[-1]
    print(f"held-out ({len(xv)} frames), block pose from the reader's reading: {h['block_px_0']:.2f} px, "
          f"{h['angle_deg_0']:.2f} deg -> after {last} refinement steps {h[f'block_px_{last}']:.2f} px, "
          f"{h[f'angle_deg_{last}']:.2f} deg (medians {h[f'block_px_median_{last}']:.2f} px, "
          f"{h[f'angle_deg_median_{last}']:.2f} deg); wrote {out} and {out.with_suffix('.png')} in {time.time() - t0:.0f} s")
    return record


if __name__ == "__main__":
    main()
