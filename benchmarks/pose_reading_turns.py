"""Does refining from several turns of the reader's pose (RefinedReader turns) cost anything on ordinary frames?

    python benchmarks/pose_reading_turns.py --data data/val20 [--every 5] [--turns 4] [--out DIR]

Every --every-th frame of the dataset's episodes is read by the shipped state reader + pose refiner, started from
the reader's pose alone (turns 1, P1's agent before session 25) and from it turned --turns ways about the T's
centroid, the refined pose the refiner would move least kept. For each: the block position and angle errors
against the recorded pose (mean, median, max), how many frames are read more than 20 deg off (P1's angle
tolerance), and which frames the turns make better or worse by more than 10 px or 10 deg (with the T's position).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from hclsm.data.clips import PushTClips  # noqa: E402
from hclsm.training.fit_pose_refiner import pose_errors_px_deg  # noqa: E402
from hclsm.world_model.pose_refiner import RefinedReader, load_pose_refiner  # noqa: E402
from hclsm.world_model.state_reader import load_reader  # noqa: E402


@torch.no_grad()
def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="dataset with observation.environment_state (e.g. data/val20)")
    p.add_argument("--every", type=int, default=5, help="read every N-th frame (default 5)")
    p.add_argument("--turns", type=int, default=4)
    p.add_argument("--reader", default=None, help="default: the shipped checkpoints/state_reader.pt")
    p.add_argument("--refiner", default=None, help="default: the shipped checkpoints/pose_refiner.pt")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.every < 1 or args.turns < 2:
        p.error(f"--every must be >= 1 and --turns >= 2, got {args.every} and {args.turns}")
    clips = PushTClips.open(args.data)
    reader, refiner = load_reader(args.reader), load_pose_refiner(args.refiner)
    readers = {"turns 1": RefinedReader(reader, refiner), f"turns {args.turns}": RefinedReader(reader, refiner,
                                                                                             turns=args.turns)}
    frames, poses = [], []
    for e in clips.episodes:
        ep = clips.episode(int(e))
        frames.append(np.array(ep["frames"])[::args.every])
        poses.append(np.asarray(ep["env_state"], dtype=np.float64)[::args.every, :3])
    frames_t = torch.from_numpy(np.concatenate(frames)).permute(0, 3, 1, 2)
    true = np.concatenate(poses)
    res = {"data": args.data, "every": args.every, "frames": len(true), "turns": args.turns}
    md = [f"Block pose read on {len(true)} frames of {args.data} (every {args.every}th), reader + pose refiner.", "",
          "| refined from | position px (mean / median / max) | angle deg (mean / median / max) | > 20 deg |",
          "|---|---|---|---|"]
    errs = {}
    for name, r in readers.items():
        read = torch.cat([r.read(frames_t[i:i + 64])[1] for i in range(0, len(frames_t), 64)])
        errs[name] = px, deg = tuple(e.numpy() for e in pose_errors_px_deg(read.double(), torch.from_numpy(true)))
        res[name] = {"px_mean": float(px.mean()), "px_median": float(np.median(px)), "px_max": float(px.max()),
                     "deg_mean": float(deg.mean()), "deg_median": float(np.median(deg)), "deg_max": float(deg.max()),
                     "over_20_deg": int((deg > 20).sum())}
        s = res[name]
        md.append(f"| {name} | {s['px_mean']:.2f} / {s['px_median']:.2f} / {s['px_max']:.1f} | {s['deg_mean']:.2f} / "
                  f"{s['deg_median']:.2f} / {s['deg_max']:.1f} | {s['over_20_deg']} |")
    # the frames the turns change by more than 10 px or 10 deg, better or worse, and where the T is in them
    (p1, d1), (pn, dn) = errs["turns 1"], errs[f"turns {args.turns}"]
    for side, mask in (("better", (p1 > pn + 10) | (d1 > dn + 10)), ("worse", (pn > p1 + 10) | (dn > d1 + 10))):
        res[side] = [{"frame": int(i), "block": true[i].round(1).tolist(), "px": [float(p1[i]), float(pn[i])],
                      "deg": [float(d1[i]), float(dn[i])]} for i in np.where(mask)[0]]
        md.append(f"\n{side} by over 10 px or 10 deg with {args.turns} turns: {len(res[side])} frames; the T at "
                  + (", ".join(f"({b['block'][0]:.0f}, {b['block'][1]:.0f})" for b in res[side]) or "-"))
    write_result(f"pose_reading_turns_{Path(args.data).name}", res, "\n".join(md), args.out)
    return res


if __name__ == "__main__":
    main()
