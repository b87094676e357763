"""How well block-dynamics fits predict one action block of pushing, binned by how close the T is to the goal.

    python benchmarks/block_dynamics_near_goal.py --data runs/rec6000/part_6020/recorded
    python benchmarks/block_dynamics_near_goal.py --data D --fits checkpoints/block_dynamics.pt,runs/bd_rec.pt --name X

Why: P2 fails on near misses (21 of 39 failures in session 15 peaked at 0.90 or more coverage), where the last
few percent take pushes of a few px, and the planner ranks pushes by what the block dynamics predict. The fits'
held-out numbers (fit_block_dynamics) average over the data's fast pushes; this script asks the planner's
question where it matters: over `--steps` env steps under the recorded agent (P2's planner executes one block
of 5 steps per replan), how far off is each fit, and does it get the *sign* of the coverage change right?

Rows: start coverage bins. Columns per fit (each a member of --fits) and for copy-last (the block stays put):
mean T-keypoint error (px) after the block; and on windows whose true coverage changes by more than 0.005,
the fraction where the fit's predicted change has the same sign (copy-last predicts no change: no column).
Windows: every `steps`-long stretch of every episode in which the block moves. Writes JSON + markdown.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import write_result  # noqa: E402
from hclsm.geometry import GOAL_POSE, tee_coverage  # noqa: E402
from hclsm.planners.costs import pose_distance  # noqa: E402

BINS = (0.0, 0.5, 0.8, 0.9, 0.95, 1.01)  # start coverage
MOVED = 0.005  # |true coverage change| over the block above which its sign counts


@torch.no_grad()
def block_errors(fits: dict, w: dict, rollout) -> dict:
    """fits {name: BlockDynamics}, windows w (fit_block_dynamics.windows) -> per-window tensors: start and true
    end coverage, copy-last's keypoint error, and per fit its keypoint error and predicted end coverage."""
    goal = torch.tensor(GOAL_POSE, dtype=torch.float32)
    start, end = w["block"][:, 0], w["block"][:, -1]
    out = {"cov_start": tee_coverage(start.double(), goal.double()).float(),
           "cov_end": tee_coverage(end.double(), goal.double()).float(),
           "copy_px": pose_distance(start, end)}
    for name, model in fits.items():
        pred = rollout(model, w)[:, -1]
        out[f"{name}_px"] = pose_distance(pred, end)
        out[f"{name}_cov"] = tee_coverage(pred.double(), goal.double()).float()
    return out


def table(err: dict, names: list[str]) -> tuple[list[dict], str]:
    """Rows per start-coverage bin (see the module docstring) as dicts and as a markdown table."""
    rows = []
    head = "| start coverage | windows | copy-last px | " + " | ".join(f"{n} px | {n} sign" for n in names) + " |"
    lines = [head, "|" + "---|" * (3 + 2 * len(names))]
    for lo, hi in zip(BINS[:-1], BINS[1:], strict=True):
        m = (err["cov_start"] >= lo) & (err["cov_start"] < hi)
        n = int(m.sum())
        if n == 0:
            continue
        dcov = err["cov_end"][m] - err["cov_start"][m]
        moved = dcov.abs() > MOVED
        row = {"bin": [lo, min(hi, 1.0)], "windows": n, "moved_windows": int(moved.sum()),
               "copy_px": err["copy_px"][m].mean().item()}
        cells = [f"{lo:.2f}-{min(hi, 1.0):.2f}", str(n), f"{row['copy_px']:.2f}"]
        for name in names:
            pred = err[f"{name}_cov"][m] - err["cov_start"][m]
            same = (torch.sign(pred[moved]) == torch.sign(dcov[moved])).float()
            row[f"{name}_px"] = err[f"{name}_px"][m].mean().item()
            row[f"{name}_sign"] = same.mean().item() if len(same) else None
            cells += [f"{row[f'{name}_px']:.2f}", "-" if row[f"{name}_sign"] is None else f"{row[f'{name}_sign']:.2f}"]
        rows.append(row)
        lines.append("| " + " | ".join(cells) + " |")
    return rows, "\n".join(lines)


def main(argv=None) -> dict:
    from hclsm.data.clips import DatasetError
    from hclsm.data.states import StateEpisodes
    from hclsm.training.checkpoint import CheckpointError
    from hclsm.training.fit_block_dynamics import episodes_of, rollout, windows
    from hclsm.world_model.block_dynamics import DEFAULT_ENSEMBLE, load_block_dynamics

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True, help="datasets with observation.environment_state")
    p.add_argument("--fits", default=",".join(str(f) for f in DEFAULT_ENSEMBLE),
                   help="comma-separated block-dynamics files (default: P2's shipped three)")
    p.add_argument("--steps", type=int, default=5, help="env steps per window (P2's planner: one block of 5)")
    p.add_argument("--name", default="block_dynamics_near_goal")
    p.add_argument("--out", default=None, help="results folder (default benchmarks/results)")
    args = p.parse_args(argv)
    if args.steps < 1:
        p.error(f"--steps must be >= 1, got {args.steps}")
    try:
        fits = {Path(f).stem: load_block_dynamics(f) for f in args.fits.split(",")}
        eps = [e for d in args.data for e in episodes_of(StateEpisodes.open(d))]
        w = windows(eps, args.steps)
    except (CheckpointError, DatasetError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    moved = (w["block"][:, -1] - w["block"][:, 0]).abs().amax(-1) > 1e-3
    w = {k: v[moved] for k, v in w.items()}
    if not len(w["block"]):
        raise SystemExit(f"error: the block never moves over {args.steps} steps in {args.data}")
    err = block_errors(fits, w, rollout)
    rows, md = table(err, list(fits))
    title = (f"Block dynamics over {args.steps} env steps under the recorded agent, windows in which the block "
             f"moves ({len(w['block'])} of them, {len(eps)} episodes of {', '.join(args.data)}). px: mean T-keypoint "
             f"error after the window; sign: on windows whose coverage changes by more than {MOVED}, how often the "
             f"fit's predicted change has the true sign.\n\n"
             f"`python benchmarks/block_dynamics_near_goal.py {' '.join(argv if argv is not None else sys.argv[1:])}`")
    write_result(args.name, {"data": args.data, "fits": args.fits.split(","), "steps": args.steps, "rows": rows},
                 f"{title}\n\n{md}", Path(args.out) if args.out else None)
    return {"rows": rows}


if __name__ == "__main__":
    main()
