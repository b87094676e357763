"""`oracle-cem`: the same CEM planner with exact copies of the true simulator as its model.

Its gap to HCLSM is the world model's fault. Each candidate is rolled from an exact restore of
the real env's current state in a private state-only gym_pusht (no rendering).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from hclsm.envs import pusht_sim
from hclsm.envs.wrappers import agent_to_world
from hclsm.eval.protocols import p1_distance
from hclsm.geometry import GOAL_POSE, tee_keypoints
from hclsm.planners.cem import CEM


def sim_costs(sim, start_state: np.ndarray, actions_world: np.ndarray, goal: np.ndarray, mode: str) -> np.ndarray:
    """Roll every candidate (K, L, 2) world-unit actions from start_state; cost of each (K,).

    mode 'task' (P2): mean keypoint distance to `goal` pose (later steps weigh more) minus coverage;
    mode 'goal' (P1): best step's distance of (agent xy, block xy) to goal[6:8], goal[:2] (per 20 px) plus
    angle error (per pi/9): the P1 success test, made continuous.
    """
    K, L = actions_world.shape[:2]
    out = np.empty(K)
    w = np.linspace(0.5, 1.0, L)
    for k in range(K):
        pusht_sim.restore(sim, start_state)
        dist, cov = np.empty(L), np.empty(L)
        for t in range(L):
            _, _, _, _, info = sim.step(actions_world[k, t])
            s = pusht_sim.get_state(sim)
            if mode == "task":
                dist[t] = np.linalg.norm(tee_keypoints(s[:3]) - tee_keypoints(goal[:3]), axis=-1).mean()
                cov[t] = info["coverage"]
            else:  # P1 succeeds at the first step within tolerance: score the best step of the horizon
                dist[t] = p1_distance(s, goal)
        if mode == "task":
            out[k] = 0.02 * (w * dist).mean() - 2.0 * (w * cov).mean()
        else:
            out[k] = dist.min() + 0.01 * dist[-1]
    return out


class OracleMPC:
    """act(obs, env) -> world action; plans on exact simulator copies of `env`'s state."""

    def __init__(self, planner: CEM, mode: str = "task", goal: np.ndarray | None = None, execute_blocks: int = 1):
        self.planner, self.mode, self.execute_blocks = planner, mode, execute_blocks
        self.goal = np.asarray(goal if goal is not None else GOAL_POSE, dtype=np.float64)
        self.sim = pusht_sim.make_env(obs_type="state", max_episode_steps=None)
        self.sim.reset(seed=0)
        self.reset()

    def reset(self, goal: np.ndarray | None = None) -> None:
        if goal is not None:
            self.goal = np.asarray(goal, dtype=np.float64)
        self.queue: list[np.ndarray] = []
        self.planner.reset()
        self.latencies: list[float] = []

    def act(self, obs: dict, env) -> np.ndarray:
        if not self.queue:
            t0 = time.perf_counter()
            start = pusht_sim.get_state(env)

            def cost(actions: torch.Tensor) -> torch.Tensor:
                return torch.from_numpy(sim_costs(self.sim, start, agent_to_world(actions.numpy()), self.goal, self.mode))

            blocks = self.planner.plan(cost, self.planner.warm_start(self.execute_blocks))
            self.latencies.append(time.perf_counter() - t0)
            fs = self.planner.cfg.frameskip
            self.queue = list(blocks[: self.execute_blocks].repeat_interleave(fs, 0).numpy())
        return agent_to_world(self.queue.pop(0))
