"""How well are P1's goal images read? And how many P1 goals, as read, would pass P1's own success test?

    python benchmarks/p1_goal_reading.py --data data/val20 [--checkpoint PATH] [--reader PATH] [--refiner PATH]
        [--turns 4] [--pairs 50]

For the protocol's (start, goal) pairs (`hclsm.eval.protocols.p1_pairs`, pair seed 0), the goal image is
rendered exactly as `run_p1` renders it and read four ways: by the world model's heads on its posterior
(`agent_position`, `block_pose`), by the state reader (`hclsm.world_model.state_reader`), and by the reader with
the pose refiner (`RefinedReader`, P1's agent), from the reader's pose and from --turns turns of it. A planner
whose cost aims at a read goal can at best reach that reading, so "read goal passes" (the read state
itself within 20 px on the 4-vector and pi/9 in angle of the true goal) bounds P1 success from above
for a cost built on that reading, however good the model's dynamics. Each pair also gets the fraction of its goal
T inside the image (`hclsm.geometry.tee_in_view`: gym_pusht's kinematic agent can push the T through a wall), and
the summary lists the pairs whose goal shows less than half of it: their readings have little to go on.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from hclsm.data.clips import PushTClips  # noqa: E402
from hclsm.envs import pusht_sim  # noqa: E402
from hclsm.eval import protocols  # noqa: E402
from hclsm.geometry import tee_in_view  # noqa: E402
from hclsm.planners.costs import pose_to_world  # noqa: E402
from hclsm.training.checkpoint import load_model  # noqa: E402
from hclsm.world_model.pose_refiner import RefinedReader, load_pose_refiner  # noqa: E402
from hclsm.world_model.state_reader import load_reader  # noqa: E402


def reading_errors(agent_px: np.ndarray, pose: np.ndarray, goal: np.ndarray) -> dict:
    """A reading (agent (2,) px, block (3,) px, px, rad) of a goal state (10,) -> its errors and the P1 test."""
    state = goal.copy()
    state[6:8], state[:3] = agent_px, pose
    pos, ang = protocols.p1_errors(state, goal)
    return {"agent_px": float(np.linalg.norm(agent_px - goal[6:8])), "block_px": float(np.linalg.norm(pose[:2] - goal[:2])),
            "angle_deg": math.degrees(ang), "passes": bool(pos < protocols.P1_POS_TOL and ang < protocols.P1_ANGLE_TOL)}


def summary(rows: list[dict]) -> dict:
    return {"agent_px": float(np.mean([r["agent_px"] for r in rows])),
            "block_px": float(np.mean([r["block_px"] for r in rows])),
            "angle_deg": float(np.mean([r["angle_deg"] for r in rows])),
            "angle_deg_median": float(np.median([r["angle_deg"] for r in rows])),
            "passes": int(sum(r["passes"] for r in rows)), "pairs": len(rows)}


@torch.no_grad()
def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="held-out dataset with observation.environment_state")
    p.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    p.add_argument("--reader", default=None, help="default: the shipped checkpoints/state_reader.pt")
    p.add_argument("--refiner", default=None, help="pose refiner file for the refined rows (default: the shipped "
                                                    "checkpoints/pose_refiner.pt, which P1's agent uses)")
    p.add_argument("--turns", type=int, default=4,
                   help="the last row refines from the reader's pose turned this many ways (RefinedReader turns); "
                        "default 4")
    p.add_argument("--pairs", type=int, default=50)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    if args.turns < 2:
        p.error(f"--turns must be >= 2 (the row with 1 is 'reader + refiner'), got {args.turns}")
    model, reader = load_model(args.checkpoint), load_reader(args.reader)
    refiner = load_pose_refiner(args.refiner)
    refined = {"reader + refiner": RefinedReader(reader, refiner),
               f"reader + refiner, {args.turns} turns": RefinedReader(reader, refiner, turns=args.turns)}
    pairs = protocols.p1_pairs(PushTClips.open(args.data), n=args.pairs, seed=0)
    env = pusht_sim.make_env(max_episode_steps=None)
    env.reset(seed=0)
    rows = {"heads": [], "reader": []} | {k: [] for k in refined}
    in_view = [tee_in_view(pair.goal_state[:3]) for pair in pairs]
    for pair in pairs:
        pusht_sim.restore_by_replay(env, pair.first_state, pair.actions)
        f = torch.from_numpy(pusht_sim.render_goal_image(env, pair.goal_state)).permute(2, 0, 1)[None]
        g = model.observe(f[:, None])
        head_agent = model.normalizer.unnormalize(model.agent_position(g)[0].double()).numpy()
        rows["heads"].append(reading_errors(head_agent, pose_to_world(model.block_pose(g)[0]).double().numpy(),
                                            pair.goal_state))
        for k, r in [("reader", reader), *refined.items()]:
            agent, pose = r.read(f)
            rows[k].append(reading_errors(agent[0].double().numpy(), pose[0].double().numpy(), pair.goal_state))
    r = {"data": args.data, "checkpoint": args.checkpoint or "shipped", "reader": args.reader or "shipped",
         "refiner": args.refiner or "shipped", "turns": args.turns, "pairs": len(pairs),
         "goal_tee_in_view": in_view} | {k: summary(v) for k, v in rows.items()} | {"per_pair": rows}
    hidden = [k for k, v in enumerate(in_view) if v < 0.5]
    md = [f"P1 goal images of {len(pairs)} {args.data} pairs (pair seed 0), read by the model's heads, by the "
          f"state reader, and by the reader + pose refiner (P1's agent). `passes`: the reading itself is within "
          f"P1's success tolerance of the true goal.", "",
          "| reader | agent (px) | block (px) | angle (deg, mean / median) | read goal passes |", "|---|---|---|---|---|"]
    for k in rows:
        s = r[k]
        md.append(f"| {k} | {s['agent_px']:.1f} | {s['block_px']:.1f} | {s['angle_deg']:.1f} / "
                  f"{s['angle_deg_median']:.1f} | {s['passes']} / {s['pairs']} |")
    md += ["", f"Pairs whose goal image shows less than half of the T: {len(hidden)} of {len(pairs)}"
           + "".join(f"\n- pair {k}: {in_view[k]:.0%} in view; the reader + refiner's reading "
                     f"{rows['reader + refiner'][k]['block_px']:.0f} px and "
                     f"{rows['reader + refiner'][k]['angle_deg']:.0f} deg off" for k in hidden)]
    write_result("p1_goal_reading", r, "\n".join(md), args.out)


if __name__ == "__main__":
    main()
