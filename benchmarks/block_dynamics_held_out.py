"""Held-out errors of block-dynamics files, side by side, on one or more datasets (what fit_block_dynamics reports
for the fit it makes, for any files fitted before).

    python benchmarks/block_dynamics_held_out.py --data data/val20 data/val20b \
        --fits checkpoints/block_dynamics_finepush_s0.pt runs/bd_walls.pt --out runs/held_out

Columns (mean T-keypoint distance, px; `fit_block_dynamics.held_out_errors`): one pushed step, one pushed step with
the T within 3 px of a wall or through it, 25 open-loop steps under the recorded agent, and those 25 steps over the
windows whose T goes 15 px or more through a wall; then copy-last (the block stays put) for one and 25 steps.
Writes block_dynamics_held_out.json + .md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import write_result  # noqa: E402
from hclsm.data.clips import DatasetError  # noqa: E402
from hclsm.data.states import StateEpisodes  # noqa: E402
from hclsm.training.checkpoint import CheckpointError  # noqa: E402
from hclsm.training.fit_block_dynamics import episodes_of, held_out_errors, windows  # noqa: E402
from hclsm.world_model.block_dynamics import load_block_dynamics  # noqa: E402

COLUMNS = ("step1_px", "step1_wall_px", "step25_px", "step25_through_px", "step1_copy_px", "step25_copy_px")


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True, help="datasets with observation.environment_state")
    p.add_argument("--fits", nargs="+", required=True, help="fit_block_dynamics files")
    p.add_argument("--out", default=None, help="folder for the JSON + markdown (default benchmarks/results)")
    args = p.parse_args(argv)
    try:
        fits = {f: load_block_dynamics(f) for f in args.fits}
        sets = {d: episodes_of(StateEpisodes.open(d)) for d in args.data}
    except (CheckpointError, DatasetError, FileNotFoundError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    rows = []
    for d, eps in sets.items():
        one, long = windows(eps, 1), windows(eps, 25, stride=5)
        rows += [{"data": d, "fit": f} | held_out_errors(m, one, long) for f, m in fits.items()]
    md = ["| data | fit | 1 pushed step | at a wall | 25 steps | 25 steps, through a wall (windows) "
          "| copy-last 1 / 25 |", "|---|---|---|---|---|---|---|"]
    md += [f"| {r['data']} | {r['fit']} | {r['step1_px']:.2f} | {r['step1_wall_px']:.2f} | {r['step25_px']:.1f} | "
           f"{r['step25_through_px']:.1f} ({r['step25_through_windows']}) | {r['step1_copy_px']:.2f} / "
           f"{r['step25_copy_px']:.1f} |" for r in rows]
    write_result("block_dynamics_held_out", {"rows": rows}, "\n".join(md), args.out)
    return rows


if __name__ == "__main__":
    main()
