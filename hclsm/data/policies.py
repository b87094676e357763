"""Data-collection policies for PushT: they act on the simulator state (env_state, see pusht_sim).

Offline world-model data must show the agent touching the block often; uniform random
targets almost never do. Every policy returns an absolute target in [0, 512]^2 (gym_pusht's
action); all but "blocks" move it at most `max_step` px from the agent per step so motions look like a pusher,
not teleports.

"blocks" acts as the planners do (hclsm.planners.mpc.chain_blocks): a target held for
BLOCK_STEPS steps, then moved by a random step of at most `block_step` px from the previous
target (not from the agent), 70% of the time toward a point near the block. The other three
policies steer the target 40 px ahead of the agent toward a waypoint held for several steps,
so the agent's motion follows from its recent velocity as well as from the action; a model
trained only on them need not learn what a held or reversed target does, which is what a
planner asks it (2026-12-15: the shipped model's agent head on imagined states was 53 px off after
25 steps of 20 px moves in which the agent moved 35, benchmarks/results/planner_actions.md). Not a
default: on the tiny preset a quarter of "blocks" episodes did not lower that drift
(benchmarks/results/blocks_policy_tiny/); the small preset is untried.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hclsm.geometry import GOAL_POSE, tee_keypoints

POLICIES = ("explore", "pusher", "random", "blocks")
BLOCK_STEPS = 5  # the "blocks" policy holds each target this many steps: the planners' frameskip (P1: 5)


@dataclass
class Policy:
    """One episode's policy: kind in POLICIES, noise std (px), own RNG."""

    kind: str
    noise: float
    rng: np.random.Generator
    max_step: float = 40.0
    target_pose: np.ndarray | None = None
    _waypoint: np.ndarray | None = None
    _hold: int = 0
    block_step: float | None = None  # "blocks": max px per block (default: drawn per episode, 10-60)
    _target: np.ndarray | None = None

    def __post_init__(self):
        if self.kind not in POLICIES:
            raise ValueError(f"unknown policy {self.kind!r}; choose from {POLICIES}")
        if self.target_pose is None:
            # Mostly the task's goal, sometimes another pose so the data covers more of the table.
            if self.rng.random() < 0.6:
                self.target_pose = GOAL_POSE.copy()
            else:
                self.target_pose = np.array([*self.rng.uniform(120, 392, 2), self.rng.uniform(-np.pi, np.pi)])
        if self.kind == "blocks" and self.block_step is None:
            self.block_step = float(self.rng.uniform(10.0, 60.0))

    def __call__(self, env_state: np.ndarray) -> np.ndarray:
        """env_state (10,) as in hclsm.envs.pusht_sim -> action (2,) float32 in [0, 512]."""
        block, agent_pos = env_state[:3], env_state[6:8]
        if self.kind == "blocks":
            return self._block_target(agent_pos, block)
        if self.kind == "random":
            desired = self._random_waypoint(agent_pos, spread=None)
        elif self.kind == "explore":
            desired = self._random_waypoint(agent_pos, spread=block[:2])
        else:
            desired = self._push(agent_pos, block)
        desired = desired + self.rng.normal(0.0, self.noise, 2)
        step = desired - agent_pos
        n = np.linalg.norm(step)
        if n > self.max_step:
            step *= self.max_step / n
        return np.clip(agent_pos + step, 0.0, 512.0).astype(np.float32)

    def _block_target(self, agent_pos, block) -> np.ndarray:
        """Hold the target for BLOCK_STEPS steps, then move it at most block_step px (noise included)."""
        if self._target is None:
            self._target, self._hold = agent_pos.astype(np.float64), 0
        if self._hold <= 0:
            if self.rng.random() < 0.7:  # toward a point near the block, so blocks of moves push it too
                aim = block[:2] + self.rng.normal(0.0, 40.0, 2) - self._target
                u = aim / max(np.linalg.norm(aim), 1e-6)
            else:
                ang = self.rng.uniform(-np.pi, np.pi)
                u = np.array([np.cos(ang), np.sin(ang)])
            move = u * self.rng.uniform(0.0, 1.0) * self.block_step + self.rng.normal(0.0, self.noise, 2)
            n = np.linalg.norm(move)
            if n > self.block_step:
                move *= self.block_step / n
            self._target = np.clip(self._target + move, 0.0, 512.0)
            self._hold = BLOCK_STEPS
        self._hold -= 1
        return self._target.astype(np.float32)

    def _random_waypoint(self, agent_pos, spread) -> np.ndarray:
        """Hold a waypoint for a few steps; around the block when `spread` is its centre."""
        if self._waypoint is None or self._hold <= 0 or np.linalg.norm(self._waypoint - agent_pos) < 8:
            if spread is None:
                self._waypoint = self.rng.uniform(20, 492, 2)
            else:
                ang = self.rng.uniform(-np.pi, np.pi)
                r = self.rng.uniform(0.0, 90.0)
                self._waypoint = np.clip(spread + r * np.array([np.cos(ang), np.sin(ang)]), 20, 492)
            self._hold = int(self.rng.integers(3, 12))
        self._hold -= 1
        return self._waypoint

    def _push(self, agent_pos, block) -> np.ndarray:
        """Push the keypoint that is furthest from its target, approaching from behind it."""
        now, goal = tee_keypoints(block), tee_keypoints(self.target_pose)
        d = goal - now
        i = int(np.argmax(np.linalg.norm(d, axis=1)))
        dist = np.linalg.norm(d[i])
        if dist < 5:
            return self._random_waypoint(agent_pos, spread=block[:2])
        u = d[i] / dist
        approach = now[i] - 22.0 * u
        if np.linalg.norm(approach - agent_pos) > 12:
            return approach
        return now[i] + min(dist, 30.0) * u
