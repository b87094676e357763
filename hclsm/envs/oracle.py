"""`oracle-cem`: the same CEM planner with exact copies of the true simulator as its model.

Its gap to HCLSM is the world model's fault. Each candidate is rolled from an exact restore of
the real env's current state in a private state-only gym_pusht (no rendering).

P2 (benchmarks/results/oracle_p2.md): candidates are scored by `p2_cost`, the best step of the
look-ahead, the same cost HCLSM's `TaskCost` uses on imagined states; when the chosen plan reaches
success inside the horizon the agent commits to it up to that step instead of replanning (the
simulator is exact, so the plan will work). What made P2 solvable was exactness: the same CEM with
candidates rolled from gym_pusht's own inexact `reset_to_state` solved 0 of 4 seeds, with exact
restores 4 of 4, whatever the cost.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from hclsm.envs import pusht_sim
from hclsm.envs.wrappers import agent_to_world
from hclsm.eval.protocols import p1_distance, p1_success
from hclsm.geometry import GOAL_POSE, tee_keypoints
from hclsm.planners.cem import CEM
from hclsm.planners.costs import SUCCESS_COVERAGE, p2_cost


def sim_rollouts(sim, start_state: np.ndarray, actions_world: np.ndarray, goal: np.ndarray, restore=pusht_sim.restore):
    """Roll every candidate (K, L, 2) world-unit actions from start_state (copied into `sim` by `restore`).

    Returns (K, L) arrays: mean T-keypoint distance to goal[:3] (px), coverage, the P1 distance
    (agent and block position to goal[6:8], goal[:2] per 20 px plus angle error per pi/9) and P1
    success; the P1 pair is zero / False when goal is only a block pose.
    """
    K, L = actions_world.shape[:2]
    kp_dist, cov, p1 = np.empty((K, L)), np.empty((K, L)), np.zeros((K, L))
    p1_ok = np.zeros((K, L), dtype=bool)
    goal_kp = tee_keypoints(goal[:3])
    for k in range(K):
        restore(sim, start_state)
        for t in range(L):
            _, _, _, _, info = sim.step(actions_world[k, t])
            s = pusht_sim.get_state(sim)
            kp_dist[k, t] = np.linalg.norm(tee_keypoints(s[:3]) - goal_kp, axis=-1).mean()
            cov[k, t] = info["coverage"]
            if goal.shape[0] >= 8:
                p1[k, t], p1_ok[k, t] = p1_distance(s, goal), p1_success(s, goal)
    return kp_dist, cov, p1, p1_ok


def goal_cost(p1: np.ndarray) -> np.ndarray:
    """(K, L) P1 distances -> (K,): P1 succeeds at the first step within tolerance, so score the best step."""
    return p1.min(1) + 0.01 * p1[:, -1]


class OracleMPC:
    """An agent of the evaluation harness (`hclsm.eval.protocols`): reset(goal_state=None), act(obs, env)
    -> world action, latencies. Plans on exact simulator copies of `env`'s state.

    mode 'task' (P2, goal = block pose) or 'goal' (P1, goal = a full environment_state).
    """

    def __init__(self, planner: CEM, mode: str = "task", goal: np.ndarray | None = None, execute_blocks: int = 1,
                 commit: bool = True):
        if mode not in ("task", "goal"):
            raise ValueError(f"oracle mode must be 'task' or 'goal', got {mode!r}")
        self.planner, self.mode, self.execute_blocks, self.commit = planner, mode, execute_blocks, commit
        self.goal = np.asarray(goal if goal is not None else GOAL_POSE, dtype=np.float64)
        self.sim = pusht_sim.make_env(obs_type="state", max_episode_steps=None)
        self.sim.reset(seed=0)
        self.reset()

    def reset(self, goal_state: np.ndarray | None = None, episode: int | None = None, **_) -> None:
        if goal_state is not None:
            self.goal = np.asarray(goal_state, dtype=np.float64)
        self.queue: list[np.ndarray] = []
        self.planner.reset(episode)
        self.latencies: list[float] = []

    def _costs(self, start: np.ndarray, actions_world: np.ndarray) -> np.ndarray:
        kp, cov, p1, _ = sim_rollouts(self.sim, start, actions_world, self.goal)
        return p2_cost(torch.from_numpy(kp), torch.from_numpy(cov)).numpy() if self.mode == "task" else goal_cost(p1)

    def _success_step(self, start: np.ndarray, steps_world: np.ndarray) -> int | None:
        """First step index at which the plan succeeds in the exact simulator, or None."""
        _, cov, _, p1_ok = sim_rollouts(self.sim, start, steps_world[None], self.goal)
        hit = cov[0] > SUCCESS_COVERAGE if self.mode == "task" else p1_ok[0]
        return int(np.argmax(hit)) if hit.any() else None

    def act(self, obs: dict, env) -> np.ndarray:
        if not self.queue:
            t0 = time.perf_counter()
            start = pusht_sim.get_state(env)

            def cost(actions: torch.Tensor) -> torch.Tensor:
                return torch.as_tensor(self._costs(start, agent_to_world(actions.numpy())))

            blocks = self.planner.plan(cost, self.planner.warm_start(self.execute_blocks))
            steps = blocks.repeat_interleave(self.planner.cfg.frameskip, 0).numpy()
            hit = self._success_step(start, agent_to_world(steps)) if self.commit else None
            self.latencies.append(time.perf_counter() - t0)
            n = hit + 1 if hit is not None else self.execute_blocks * self.planner.cfg.frameskip
            self.queue = list(steps[:n])
        return agent_to_world(self.queue.pop(0))
