"""Which planner design makes `oracle-cem` (CEM on exact simulator copies) solve P2: an ablation.

    python benchmarks/oracle_p2.py [--seeds 1000 1001 1002 1003] [--variants best+commit best mean]

Variants, all CEM 64 x 3 (8 elites), 8 blocks x 5 steps = 40-step look-ahead, replanning every 5 steps:
- `mean`: the earlier cost, keypoint distance and coverage averaged over the horizon (later steps
  weighted up) — the design EVAL.md measured at avg max reward 0.89 and no success;
- `best`: `hclsm.planners.costs.p2_cost`, each candidate scored by its best step;
- `best+commit`: `best`, and a plan that reaches success inside its horizon is executed to that step;
- `mean-inexact`: `mean` with candidates rolled from gym_pusht's own `reset_to_state` (agent and
  block pose only; it lands the block off the requested pose, tests/test_pusht_sim.py) instead of
  our exact restore: a model that is almost, not exactly, the simulator.
Writes oracle_p2.json / oracle_p2.md under benchmarks/results; variants already there for the same
seeds are kept, so one variant can be rerun alone.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, write_result  # noqa: E402

from hclsm.envs import oracle  # noqa: E402
from hclsm.eval import protocols  # noqa: E402
from hclsm.planners import CEM, PlannerConfig  # noqa: E402


def gym_reset_to_state(sim, state: np.ndarray) -> None:
    """gym_pusht's own state reset: [agent x, agent y, block x, block y, block angle], velocities lost."""
    sim.reset(options={"reset_to_state": [state[6], state[7], state[0], state[1], state[2]]})


class MeanCostOracle(oracle.OracleMPC):
    """The pre-ablation P2 cost: horizon means of keypoint distance and coverage, later steps weighted up."""

    def __init__(self, planner, restore=None):
        super().__init__(planner, commit=False)
        self.restore = restore or oracle.pusht_sim.restore

    def _costs(self, start, actions_world):
        kp, cov, _, _ = oracle.sim_rollouts(self.sim, start, actions_world, self.goal, self.restore)
        w = np.linspace(0.5, 1.0, kp.shape[1])
        return 0.02 * (w * kp).mean(1) - 2.0 * (w * cov).mean(1)


def make(variant: str, seed: int = 0):
    planner = CEM(PlannerConfig(samples=64, iterations=3, elites=8, horizon=8, frameskip=5, seed=seed))
    if variant == "mean":
        return MeanCostOracle(planner)
    if variant == "mean-inexact":
        return MeanCostOracle(planner, restore=gym_reset_to_state)
    if variant in ("best", "best+commit"):
        return oracle.OracleMPC(planner, commit=variant == "best+commit")
    raise SystemExit(f"error: unknown variant {variant!r}; use best+commit, best, mean or mean-inexact")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001, 1002, 1003])
    p.add_argument("--variants", nargs="+", default=["best+commit", "best", "mean"])
    p.add_argument("--out", default=None)
    args = p.parse_args()
    res = {}
    old = RESULTS / "oracle_p2.json" if args.out is None else Path(args.out) / "oracle_p2.json"
    prev = json.loads(old.read_text()) if old.exists() else {}
    if prev.get("seeds") == args.seeds:
        res = prev["variants"]
    for v in args.variants:
        t0 = time.perf_counter()
        eps = protocols.run_p2(make(v), args.seeds, 300)
        s = protocols.summarize(eps, "p2")
        res[v] = s | {"per_episode": [(e.success, e.steps, e.max_reward) for e in eps], "wall_s": time.perf_counter() - t0}
        print(v, s["success_rate"], s["avg_max_reward"], flush=True)
    rows = []
    for v, s in res.items():
        steps = ", ".join(str(n) if ok else "-" for ok, n, _ in s["per_episode"])
        rows.append(f"| {v} | {s['success_rate']:.2f} | {s['avg_max_reward']:.3f} | {steps} | {s['latency_mean_s']:.2f} s |")
    md = (f"P2 with the exact simulator as the model, seeds {args.seeds}, CEM 64 x 3, 40-step look-ahead\n\n"
          "| variant | success | avg max reward | steps to success per seed | replan mean |\n|---|---|---|---|---|\n"
          + "\n".join(rows))
    write_result("oracle_p2", {"seeds": args.seeds, "variants": res}, md, args.out)


if __name__ == "__main__":
    main()
