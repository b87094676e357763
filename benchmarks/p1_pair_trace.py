"""Where does a P1 pair go? The true agent and block errors every few env steps of chosen pairs.

    python benchmarks/p1_pair_trace.py --pairs p1_pairs_val20.npz --indices 10,23,46 [--every 5] [-- OPTIONS]

Plays the pairs (of an export of benchmarks/p1_exported_pairs.py) with the agent agents/plan_pusht.py builds
from OPTIONS (`--protocol p1` implied, CPU) and prints, every `--every` env steps, the agent's and the block's
distance to their goal (px) and the block's angle error (deg), from the simulator's own state, then the result.
With --out, the same rows as JSON: {pair index: {"rows": [[step, agent px, block px, angle deg], ...],
"success": bool, "steps": int, "readings": [[step, px, deg], ...], "goal_reading": [px, deg], "extra": {...}}}:
"readings" are the errors of the block pose each replan starts from (the reader's, for the hclsm agent with a
reader) against the simulator's at that step, "goal_reading" the error of the goal image's reading against the goal
state, "extra" the episode's scalar results (final errors, the agent's counts).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from agents import plan_pusht  # noqa: E402
from benchmarks.common import WatchedAgent, split_at_dashes, write_json  # noqa: E402
from benchmarks.p1_exported_pairs import load_pairs  # noqa: E402
from hclsm.eval import protocols  # noqa: E402
from hclsm.training.fit_pose_refiner import pose_errors_px_deg  # noqa: E402


def goal_errors(state: np.ndarray, goal: np.ndarray) -> tuple[float, float, float]:
    """States (10,) -> (agent px, block px, block angle deg) from state to goal."""
    angle = protocols.p1_errors(state, goal)[1]
    return (float(np.linalg.norm(state[6:8] - goal[6:8])), float(np.linalg.norm(state[:2] - goal[:2])),
            math.degrees(angle))


def pose_errors(pose, true_pose) -> tuple[float, float]:
    """(x, y, angle) read against (x, y, angle) true (env-state convention, as the reader's) -> (px, deg)."""
    px, deg = pose_errors_px_deg(torch.as_tensor(np.asarray(pose, dtype=np.float64))[None],
                                 torch.as_tensor(np.asarray(true_pose, dtype=np.float64)[:3])[None])
    return float(px[0]), float(deg[0])


class TracedAgent(WatchedAgent):
    """Keeps [step, *goal_errors] of the real env's state before every `every`-th action of the episode, and
    [step, px, deg]: the error of the block pose each replan's cost starts from (the reader's reading of the present
    frame, `block_now`) against the simulator's pose at that step."""

    def __init__(self, agent, every: int):
        super().__init__(agent)
        self.every, self.rows, self.readings, self.t = every, [], [], 0
        self.watch_costs(self._note_reading)

    def _note_reading(self, cost):
        now = getattr(cost, "block_now", None)
        if now is not None:
            self.readings.append([self.t - 1, *pose_errors(now.detach().double().cpu().numpy(), self.state[:3])])
        return cost

    def before_reset(self) -> None:
        self.rows, self.readings, self.t = [], [], 0

    def before_act(self) -> None:
        if self.t % self.every == 0:
            self.rows.append([self.t, *goal_errors(self.state, self.goal_state)])
        self.t += 1


def main(argv=None) -> dict:
    argv, agent_args = split_at_dashes(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", required=True, help="the .npz benchmarks/p1_exported_pairs.py export wrote")
    p.add_argument("--indices", required=True, help="comma-separated pair indices, e.g. 10,23,46")
    p.add_argument("--every", type=int, default=5, help="env steps between rows (default 5: one action block)")
    p.add_argument("--out", default=None, help="also write the rows as JSON to this file")
    args = p.parse_args(argv)
    if not Path(args.pairs).is_file():
        raise SystemExit(f"error: --pairs {args.pairs}: no such file (run benchmarks/p1_exported_pairs.py export)")
    if args.every < 1:
        raise SystemExit(f"error: --every must be >= 1, got {args.every}")
    pairs = load_pairs(args.pairs, None)
    try:
        indices = [int(i) for i in args.indices.split(",")]
    except ValueError:
        raise SystemExit(f"error: --indices {args.indices!r}: comma-separated whole numbers, e.g. 10,23,46") from None
    if bad := [i for i in indices if not 0 <= i < len(pairs)]:
        raise SystemExit(f"error: --indices {bad}: the file holds pairs 0-{len(pairs) - 1}")
    agent_opts = plan_pusht.make_parser().parse_args(["--protocol", "p1", "--device", "cpu", "--no-video",
                                                      *agent_args])
    traced = TracedAgent(plan_pusht.build_agent(agent_opts, torch.device("cpu"))[0], args.every)
    out = {}
    for i in indices:
        res = protocols.run_p1(traced, [pairs[i]])[0]
        print(f"pair {i}:")
        for step, agent, block, angle in traced.rows:
            print(f"  step {step:2d}: agent {agent:6.1f} px, block {block:6.1f} px, angle {angle:6.1f} deg")
        print(f"  success {res.success} after {res.steps} steps, final distance {res.extra['final_distance']:.2f}")
        # (numpy scalars, such as a success flag that is a numpy bool, as Python ones: json writes no numpy types)
        out[i] = {"rows": traced.rows, "success": bool(res.success), "steps": int(res.steps),
                  "readings": traced.readings,
                  "extra": {k: getattr(v, "item", lambda v=v: v)() for k, v in res.extra.items() if np.isscalar(v)}}
        goal = (getattr(traced.agent, "goal_cost_args", None) or {}).get("goal_pose")
        if goal is not None:  # the goal image as the agent read it
            out[i]["goal_reading"] = pose_errors(goal.detach().double().cpu().numpy(), pairs[i].goal_state[:3])
            print(f"  goal image read {out[i]['goal_reading'][0]:.1f} px, {out[i]['goal_reading'][1]:.1f} deg off")
        if traced.readings:
            r = np.array(traced.readings)[:, 1:]
            print(f"  present pose read at {len(r)} replans: block {r[:, 0].mean():.1f} px mean ({r[:, 0].max():.1f} "
                  f"max), angle {r[:, 1].mean():.1f} deg mean ({r[:, 1].max():.1f} max)")
    if args.out:
        write_json(args.out, out)
    return out


if __name__ == "__main__":
    main()
