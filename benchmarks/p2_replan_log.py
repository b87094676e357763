"""What the P2 agent sees at each replan, beside the truth: where an episode stalls, and whether the reading is why.

    python benchmarks/p2_replan_log.py --seeds 1030 --out runs/replan_log_1030      # one episode, CPU, ~1-2 min
    python benchmarks/p2_replan_log.py --seeds 1000 --episodes 2 -- --no-push-primitives

Runs agents/plan_pusht.py's P2 (GIFs off; options after `--` go to it) with the default hclsm agent and writes
OUT/replans.json: per replan, the episode step, the true coverage, the coverage of the block pose the agent read
(state reader + pose refiner), that reading's error (mean T-keypoint distance, px; angle, deg) and the agent's
position, and prints a table of every 10th replan per episode.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from agents import plan_pusht  # noqa: E402
from benchmarks.common import WatchedAgent, run_p2_wrapped  # noqa: E402
from hclsm.geometry import GOAL_POSE, tee_coverage, wrap_angle  # noqa: E402
from hclsm.planners.costs import pose_distance  # noqa: E402


class LoggedAgent(WatchedAgent):
    """Wraps a plan_pusht ModelAgent: at each replan (each cost the MPC makes) it notes the reading against the
    real env's state."""

    def __init__(self, agent, rows: list):
        super().__init__(agent)
        self.rows, self.seed, self.t = rows, None, 0
        self.watch_costs(self._log)

    def _log(self, cost):
        if cost.block_now is not None:
            read = cost.block_now.detach().double().cpu()
            true, goal = torch.as_tensor(self.state[:3]), torch.as_tensor(GOAL_POSE)
            self.rows.append({
                "seed": self.seed, "step": self.t,
                "true_coverage": float(tee_coverage(true, goal)), "read_coverage": float(tee_coverage(read, goal)),
                "read_error_px": float(pose_distance(read, true)),
                "read_error_deg": float(np.degrees(abs(wrap_angle(read[2] - true[2])))),
                "agent_px": [float(v) for v in self.state[6:8]]})
        return cost

    def before_reset(self) -> None:
        self.seed, self.t = self.episode, 0

    def act(self, obs, env):
        action = super().act(obs, env)
        self.t += 1  # a replan's row holds the number of steps played before it
        return action


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seeds", type=int, default=1000)
    p.add_argument("--out", default="out/p2_replan_log")
    p.add_argument("rest", nargs="*", help="after --: more agents/plan_pusht.py options")
    args = p.parse_args(argv)
    rows: list[dict] = []

    def logged(agent):
        if not isinstance(agent, plan_pusht.ModelAgent) or agent.reader is None:
            raise SystemExit("error: the log reads the hclsm agent's block reading; leave --agent and --reader as they are")
        return LoggedAgent(agent, rows)

    run_p2_wrapped(logged, args.episodes, args.seeds, args.out, args.rest)
    out = Path(args.out) / "replans.json"
    out.write_text(json.dumps(rows, indent=1))
    print("| seed | step | true coverage | read coverage | reading error px / deg | agent px |\n|---|---|---|---|---|---|")
    for i, r in enumerate(rows):
        if i % 10 == 0:
            print(f"| {r['seed']} | {r['step']} | {r['true_coverage']:.3f} | {r['read_coverage']:.3f} | "
                  f"{r['read_error_px']:.2f} / {r['read_error_deg']:.2f} | {r['agent_px'][0]:.0f}, {r['agent_px'][1]:.0f} |")
    print(f"wrote {out}")
    return rows


if __name__ == "__main__":
    main()
