"""At chosen replans of a P2 episode, every plan the agent scored, played out in the real simulator: whether a
plan that helps was among them, and what the agent's models said of it.

    python benchmarks/p2_stall_probe.py --seeds 1002 --steps 150,200,250 --out runs/probe_1002   # CPU, ~2 min

Almost every failed P2 episode ends in a stall: the T's coverage flat for 100 steps or more, short of 0.95 (26 of
31 failures of session 16's 50 seeds). Runs agents/plan_pusht.py's P2 (GIFs off; options after `--` go to it) with
the default hclsm agent. At the first replan at or after each of --steps, it takes the candidates of that replan
(CEM's plan and the push plans, WorldModelMPC._best_of), and for each one: the agent's cost, each block-dynamics
fit's predicted best coverage along the plan, and the best coverage the plan really reaches, played from the
simulator's exact state. Writes OUT/probes.json and prints per probe: how many plans really raise the coverage or
reach 0.95, the plan chosen, and the really best plan with its rank under the agent's cost.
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
from hclsm.envs import pusht_sim  # noqa: E402
from hclsm.geometry import GOAL_POSE, tee_coverage  # noqa: E402
from hclsm.planners.costs import PlannedActions  # noqa: E402

RAISE = 0.005  # a plan "raises" the coverage when its best step is this much above the present's


class ProbedAgent(WatchedAgent):
    """Wraps a plan_pusht ModelAgent; at the first replan at or after each step of `steps` it probes the
    candidates that replan scored (`probe`) and appends the result to `rows`."""

    def __init__(self, agent, steps: list[int], rows: list):
        super().__init__(agent)
        self.steps, self.rows, self.seed, self.t, self.todo, self.scored = steps, rows, None, 0, [], None
        best_of = agent.mpc._best_of

        def spy(plan, proposed, cost, state):  # keeps what the replan scored, changes nothing
            self.scored = (plan, proposed, cost)
            return best_of(plan, proposed, cost, state)

        agent.mpc._best_of = spy
        self.sim = pusht_sim.make_env(obs_type="state", max_episode_steps=None)

    def before_reset(self) -> None:
        self.seed, self.t, self.todo = self.episode, 0, sorted(self.steps)

    def act(self, obs, env):
        replan = not self.agent.mpc.queue
        self.scored = None
        action = super().act(obs, env)
        if replan and self.scored is not None and self.todo and self.t >= self.todo[0]:
            while self.todo and self.todo[0] <= self.t:
                self.todo.pop(0)
            self.rows.append({"seed": self.seed, "step": self.t} | self.probe(*self.scored))
        self.t += 1
        return action

    @torch.no_grad()
    def probe(self, plan, proposed, cost) -> dict:
        mpc, norm = self.agent.mpc, self.agent.model.normalizer
        cand = torch.cat([plan[None], proposed.to(plan)]).clamp(-1.0, 1.0)  # as _best_of scores them
        actions = cand.repeat_interleave(mpc.planner.cfg.frameskip, 1)  # (K, L, 2) normalised
        agent_cost = cost(PlannedActions(actions)).double()
        path = cost.agent_path(actions)
        poses = cost.block_path(norm.unnormalize(path), norm.unnormalize(actions))  # (M, K, L, 3) or (K, L, 3)
        poses = poses if poses.dim() == 4 else poses[None]
        goal = torch.as_tensor(GOAL_POSE, dtype=poses.dtype)
        predicted = tee_coverage(poses, goal).amax(-1).double()  # (M, K) each fit's best coverage on the plan
        pusht_sim.restore(self.sim, self.state)
        now = pusht_sim.coverage(self.sim)
        px = norm.unnormalize(actions.double()).clamp(0.0, 512.0).numpy().astype(np.float32)
        true_best = np.zeros(cand.shape[0])
        for k in range(cand.shape[0]):  # each plan from the exact present, as the env would play it
            pusht_sim.restore(self.sim, self.state)
            true_best[k] = max(float(self.sim.step(a)[4]["coverage"]) for a in px[k])
        chosen = int(torch.where(torch.isfinite(agent_cost), agent_cost, torch.inf).argmin())
        best = int(true_best.argmax())
        rank = int((agent_cost < agent_cost[best]).sum())  # 0: the agent's own choice
        return {"coverage_now": now, "plans": int(cand.shape[0]),
                "plans_raising": int((true_best > now + RAISE).sum()), "plans_succeeding": int((true_best > 0.95).sum()),
                "chosen": {"index": chosen, "true_best_coverage": float(true_best[chosen]),
                           "predicted_best_coverage": predicted[:, chosen].tolist()},
                "really_best": {"index": best, "true_best_coverage": float(true_best[best]), "rank_by_agent_cost": rank,
                                "predicted_best_coverage": predicted[:, best].tolist()},
                "env_state": self.state.tolist(), "targets_px": norm.unnormalize(cand.double()).tolist(),
                "agent_cost": agent_cost.tolist(), "true_best_coverage": true_best.tolist(),
                "predicted_best_coverage": predicted.tolist()}


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=1002, help="the P2 reset seed of the one episode probed")
    p.add_argument("--steps", default="150,200,250", help="comma-separated env steps to probe at (the next replan)")
    p.add_argument("--out", default="out/p2_stall_probe")
    p.add_argument("rest", nargs="*", help="after --: more agents/plan_pusht.py options")
    args = p.parse_args(argv)
    try:
        steps = [int(s) for s in args.steps.split(",")]
    except ValueError:
        p.error(f"--steps {args.steps!r}: give whole env steps, e.g. 150,200")
    rows: list[dict] = []

    def probed(agent):
        if not isinstance(agent, plan_pusht.ModelAgent) or agent.mpc.proposals is None or agent.block_dynamics is None:
            raise SystemExit("error: the probe reads the hclsm agent's push plans and block dynamics; keep their defaults")
        return ProbedAgent(agent, steps, rows)

    run_p2_wrapped(probed, 1, args.seeds, args.out, args.rest)
    out = Path(args.out) / "probes.json"
    out.write_text(json.dumps(rows))
    print("| seed | step | coverage now | plans | really raise / reach 0.95 | chosen: true best (fits' predicted) | "
          "really best: true (fits' predicted), rank by agent cost |\n|---|---|---|---|---|---|---|")
    for r in rows:
        c, b = r["chosen"], r["really_best"]
        pred = lambda v: "/".join(f"{x:.3f}" for x in v)  # noqa: E731
        print(f"| {r['seed']} | {r['step']} | {r['coverage_now']:.3f} | {r['plans']} | {r['plans_raising']} / "
              f"{r['plans_succeeding']} | {c['true_best_coverage']:.3f} ({pred(c['predicted_best_coverage'])}) | "
              f"{b['true_best_coverage']:.3f} ({pred(b['predicted_best_coverage'])}), {b['rank_by_agent_cost']} |")
    print(f"wrote {out}")
    return rows


if __name__ == "__main__":
    main()
