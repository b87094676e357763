"""How well are block poses read near P2's goal, where success is decided? Reader alone vs reader + pose refiner.

    python benchmarks/pose_reading_near_goal.py            # 2 x 150 frames, CPU, about 20 s

Renders frames with gym_pusht's own renderer (`hclsm.envs.pusht_sim.render_goal_image`) with the T drawn
around the goal pose (Gaussian offsets of 40 px / 0.6 rad, then 10 px / 0.15 rad: over the green goal T,
which the offline data's frames rarely show) and the agent 70-110 px from the T's origin, and prints the
position and angle errors of the shipped state reader, and of the pose refiner started from it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from hclsm.envs import pusht_sim  # noqa: E402
from hclsm.geometry import GOAL_POSE  # noqa: E402
from hclsm.training.fit_pose_refiner import pose_errors_px_deg  # noqa: E402
from hclsm.world_model.pose_refiner import load_pose_refiner  # noqa: E402
from hclsm.world_model.state_reader import load_reader  # noqa: E402

SPREADS = (("within ~40 px / 0.6 rad of the goal", 40.0, 0.6), ("within ~10 px / 0.15 rad", 10.0, 0.15))


def near_goal_frames(n: int, spread_px: float, spread_rad: float, rng) -> tuple[torch.Tensor, torch.Tensor]:
    """(n, 3, 96, 96) uint8 frames and their (n, 3) block poses px/rad around GOAL_POSE."""
    env = pusht_sim.make_env()
    env.reset(seed=0)
    frames, poses = [], []
    for _ in range(n):
        block = GOAL_POSE + rng.normal(0, 1, 3) * np.array([spread_px, spread_px, spread_rad])
        ang, r = rng.uniform(0, 2 * np.pi), rng.uniform(70, 110)
        agent = block[:2] + r * np.array([np.cos(ang), np.sin(ang)])
        frames.append(pusht_sim.render_goal_image(env, np.array([*block, 0, 0, 0, *agent, 0, 0])))
        poses.append(block)
    return torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2), torch.tensor(np.stack(poses)).float()


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=150, help="frames per spread")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--reader", default=None, help="state reader file (default: the shipped one)")
    p.add_argument("--pose-refiner", default=None, help="pose refiner file (default: the shipped one)")
    args = p.parse_args(argv)
    reader, refiner = load_reader(args.reader), load_pose_refiner(args.pose_refiner)
    rng = np.random.default_rng(args.seed)
    rows = []
    print("| frames | read by | position mean / median / 90th pct (px) | angle mean / median / 90th pct (deg) |\n"
          "|---|---|---|---|")
    for name, px, rad in SPREADS:
        x, y = near_goal_frames(args.frames, px, rad, rng)
        with torch.no_grad():
            read = reader.read(x)[1]
            refined = refiner.refine(x, read)
        for who, pose in (("state reader", read), ("+ pose refiner", refined)):
            d, a = pose_errors_px_deg(pose, y)
            rows.append({"frames": name, "read_by": who, "px": [d.mean().item(), d.median().item(), d.quantile(0.9).item()],
                         "deg": [a.mean().item(), a.median().item(), a.quantile(0.9).item()]})
            print(f"| {name} | {who} | {' / '.join(f'{v:.2f}' for v in rows[-1]['px'])} | "
                  f"{' / '.join(f'{v:.2f}' for v in rows[-1]['deg'])} |")
    return rows


if __name__ == "__main__":
    main()
