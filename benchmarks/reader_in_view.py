"""How well the state reader (and the pose refiner after it) read the block when part of the T is out of view.

gym_pusht's kinematic agent can push the T through a wall, off the rendered table; P1 has goals like that. This
reads every frame of a dataset with the reader alone and with the refiner after it (as P1's agent reads its goal
image and each present frame), and tabulates the block's position and angle errors by the share of the T's area
in view (`hclsm.geometry.tee_in_view`).

    python benchmarks/reader_in_view.py --data data/offtable_val.npz [--reader F] [--refiner F] [--out F.json]

Data with the T partly off the table: `python -m hclsm.data.generate --out D.npz --policy-mix offtable=1`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from hclsm.data.clips import PushTClips  # noqa: E402
from hclsm.geometry import tee_in_view  # noqa: E402
from hclsm.training.fit_heads import pose_errors  # noqa: E402
from hclsm.training.fit_reader import frames_and_targets  # noqa: E402
from hclsm.world_model.losses import pose_target  # noqa: E402
from hclsm.world_model.pose_refiner import RefinedReader, load_pose_refiner  # noqa: E402
from hclsm.world_model.state_reader import load_reader  # noqa: E402

BANDS = ((0.0, 0.5), (0.5, 0.8), (0.8, 0.95), (0.95, 0.999), (0.999, 1.01))  # share of the T in view


@torch.no_grad()
def by_view(reader, refiner, frames: torch.Tensor, targets: torch.Tensor, view: np.ndarray, batch: int = 256) -> list:
    """Rows per band of `view`: frames, and each reading's mean position error (px), mean / median angle error."""
    refined = RefinedReader(reader, refiner)
    reads = {"reader": [], "reader + refiner": []}
    for i in range(0, len(frames), batch):
        f = frames[i:i + batch]
        reads["reader"].append(reader.read(f)[1])
        reads["reader + refiner"].append(refined.read(f)[1])
    reads = {k: pose_target(torch.cat(v).double()) for k, v in reads.items()}  # the layout pose_errors reads
    rows = []
    for lo, hi in BANDS:
        m = torch.from_numpy((view >= lo) & (view < hi))
        if not m.any():
            continue
        row = {"in_view": [lo, min(hi, 1.0)], "frames": int(m.sum())}
        for name, out in reads.items():
            pos, ang = pose_errors(out[m], targets[m][:, 2:])
            row[name] = {"block_px": pos.mean().item(), "angle_deg": ang.mean().item(),
                         "angle_deg_median": ang.median().item()}
        rows.append(row)
    return rows


def main(argv=None) -> list:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a dataset with observation.environment_state (folder or .npz)")
    p.add_argument("--reader", default=None, help="state reader file (default: the shipped one)")
    p.add_argument("--refiner", default=None, help="pose refiner file (default: the shipped one)")
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    args = p.parse_args(argv)
    clips = PushTClips.open(args.data)
    frames, targets = frames_and_targets(clips)
    states = np.concatenate([clips.episode(int(e))["env_state"] for e in clips.episodes])
    view = np.array([tee_in_view(s[:3]) for s in states])
    rows = by_view(load_reader(args.reader), load_pose_refiner(args.refiner), frames, targets, view)
    print("| T in view | frames | reader: px, deg (median) | reader + refiner: px, deg (median) |\n|---|---|---|---|")
    for r in rows:
        cells = [f"{r[k]['block_px']:.1f}, {r[k]['angle_deg']:.1f} ({r[k]['angle_deg_median']:.1f})"
                 for k in ("reader", "reader + refiner")]
        print(f"| {r['in_view'][0]:g}-{r['in_view'][1]:g} | {r['frames']} | {cells[0]} | {cells[1]} |")
    if args.out:
        Path(args.out).write_text(json.dumps({"data": args.data, "reader": args.reader or "shipped",
                                              "refiner": args.refiner or "shipped", "rows": rows}, indent=2))
    return rows


if __name__ == "__main__":
    main()
