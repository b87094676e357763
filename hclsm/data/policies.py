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

"finepush" starts its episode with the T near the goal (`start_state`: a few px and degrees off, the agent
clear of it) and plays the P2 planner's own push plans (hclsm.planners.push_primitives, with depths down to
1 px), each block held BLOCK_STEPS steps, with a random move of up to 30 px now and then. Why: on 40 of the P2
agent's own episodes the block dynamics were barely better than copy-last once coverage passed 0.8 (2.5-3.1 px
against 2.8-3.8 after one 5-step block, benchmarks/block_dynamics_near_goal.py, 2026-12-18), and the other
policies seldom push a T that is nearly in place.

"wallpush" starts its episode with the T 2-60 px from a wall's face (at rest, any angle) and the agent on the T's
far side, then moves like "blocks" with larger moves (30-100 px a block), 75% of them aimed through the T toward
the nearest wall, 20-120 px past the T's position. gym_pusht's agent is kinematic, so it drives the T into the wall.
Why: the P1 pairs every planner version misses have their goal T 32-86 px through a wall, and our planner solves
them with exact block motion but not with the learned one (2026-12-22, session 28). Not a default: in 1,200 such
episodes the T sits at a wall in a third of the steps but goes 30 px or more through one in only 22 episodes (the
T tunnels when squeezed at speed, which the other policies' 40 px steps do as often), and wall-aware fits with them
planned worse in P1, 88/100 against 93 (benchmarks/results/default_2026-12-22/session29/).

"offtable" starts its episode with the T partly off the table, 30-95% of it in view (`hclsm.geometry.tee_in_view`;
at rest, any angle) and the agent clear of it, then moves like "explore". Why: the state reader, trained on frames
with the whole T in view, reads such a T 44-50 px and 82-106 deg off on average (2 px and 1 deg with the whole T in
view; `benchmarks/reader_in_view.py`, session 51), and 9 of P1's 100 goal images show 48-95% of their T (session 46).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hclsm.geometry import GOAL_POSE, WALL_HIGH, WALL_LOW, tee_keypoints

POLICIES = ("explore", "pusher", "random", "blocks", "finepush", "wallpush", "offtable")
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
    block_step: float | None = None  # max px per block (default: drawn per episode, "blocks" 10-60, "wallpush" 30-100)
    _target: np.ndarray | None = None
    _queue: list | None = None  # "finepush": the targets still to play, one per env step

    def __post_init__(self):
        if self.kind not in POLICIES:
            raise ValueError(f"unknown policy {self.kind!r}; choose from {POLICIES}")
        if self.target_pose is None:
            # Mostly the task's goal, sometimes another pose so the data covers more of the table.
            if self.rng.random() < 0.6:
                self.target_pose = GOAL_POSE.copy()
            else:
                self.target_pose = np.array([*self.rng.uniform(120, 392, 2), self.rng.uniform(-np.pi, np.pi)])
        if self.kind in ("blocks", "wallpush") and self.block_step is None:
            # "wallpush" moves faster: a T tips through a wall's thin segment only when it hits it at speed
            low, high = (10.0, 60.0) if self.kind == "blocks" else (30.0, 100.0)
            self.block_step = float(self.rng.uniform(low, high))

    def __call__(self, env_state: np.ndarray) -> np.ndarray:
        """env_state (10,) as in hclsm.envs.pusht_sim -> action (2,) float32 in [0, 512]."""
        block, agent_pos = env_state[:3], env_state[6:8]
        if self.kind == "finepush":
            return self._fine_push(agent_pos, block)
        if self.kind == "blocks":
            return self._block_target(agent_pos, block)
        if self.kind == "wallpush":
            return self._block_target(agent_pos, block, toward_wall=True)
        if self.kind == "random":
            desired = self._random_waypoint(agent_pos, spread=None)
        elif self.kind in ("explore", "offtable"):
            desired = self._random_waypoint(agent_pos, spread=block[:2])
        else:
            desired = self._push(agent_pos, block)
        desired = desired + self.rng.normal(0.0, self.noise, 2)
        step = desired - agent_pos
        n = np.linalg.norm(step)
        if n > self.max_step:
            step *= self.max_step / n
        return np.clip(agent_pos + step, 0.0, 512.0).astype(np.float32)

    def start_state(self, env_state: np.ndarray) -> np.ndarray:
        """The state an episode starts from, given reset's: reset's own, but for "finepush" the T near the goal
        (offsets Gaussian, their scale log-uniform in 1-25 px and 1-25 deg) at rest, and the agent 20-100 px from
        the T's centre where its disc is clear of the T; for "wallpush" the T 2-60 px from a random wall's
        face (its nearest corner; any angle, at rest) and the agent 40-110 px from its position, away from that wall;
        for "offtable" the T with 30-95% of its area in view (at rest, any angle) and the agent 40-110 px from it."""
        if self.kind not in ("finepush", "wallpush", "offtable"):
            return env_state
        import torch

        from hclsm.geometry import tee_distance, to_block_frame

        s = np.array(env_state, dtype=np.float64)
        if self.kind == "finepush":
            pos_scale, ang_scale = np.exp(self.rng.uniform(np.log(1.0), np.log(25.0), 2))
            s[:2] = GOAL_POSE[:2] + self.rng.normal(0.0, pos_scale, 2)
            s[2] = GOAL_POSE[2] + np.radians(self.rng.normal(0.0, ang_scale))
            radii, away = (20.0, 100.0), None
        elif self.kind == "offtable":
            from hclsm.geometry import tee_in_view

            for _ in range(1000):  # rejection sampling
                s[:2], s[2] = self.rng.uniform(-60.0, 572.0, 2), self.rng.uniform(-np.pi, np.pi)
                if 0.3 <= tee_in_view(s[:3]) <= 0.95:
                    break
            radii, away = (40.0, 110.0), None
        else:
            axis, side = int(self.rng.integers(2)), int(self.rng.integers(2))
            s[:2], s[2] = self.rng.uniform(150.0, 362.0, 2), self.rng.uniform(-np.pi, np.pi)
            kp = tee_keypoints(s[:3])
            # the T's own gap to the chosen wall (its corners, not its position), and none through another wall
            low, high = kp.min(0) - WALL_LOW, WALL_HIGH - kp.max(0)
            gap = self.rng.uniform(2.0, 60.0)
            s[:2] += np.maximum(2.0 - low, 0.0) - np.maximum(2.0 - high, 0.0)
            s[axis] += gap - low[axis] if side == 0 else high[axis] - gap
            radii, away = (40.0, 110.0), np.eye(2)[axis] * (1.0 if side == 0 else -1.0)  # points from the wall inward
        s[3:6] = 0.0
        for _ in range(100):  # a point outside the T: rejection, a handful of tries
            ang, r = self.rng.uniform(-np.pi, np.pi), self.rng.uniform(*radii)
            u = np.array([np.cos(ang), np.sin(ang)])
            if away is not None and u @ away < 0.3:
                continue
            agent = s[:2] + r * u
            local = to_block_frame(torch.as_tensor(s[:3]), torch.as_tensor(agent)[None])
            if float(tee_distance(local)[0]) > 16.0 and (agent > 15).all() and (agent < 497).all():
                break
        s[6:8], s[8:10] = agent, 0.0
        return s

    def _fine_push(self, agent_pos, block) -> np.ndarray:
        """Play the next target of a push plan around the present block (or of a random move), see above."""
        if not self._queue:
            import torch

            from hclsm.planners.push_primitives import PushPrimitives

            if self.rng.random() < 0.8:
                pushes = int(self.rng.integers(1, 4))
                plans = PushPrimitives(depths_px=(1.0, 2.0, 4.0, 8.0, 15.0), angles_deg=(-45.0, -20.0, 0.0, 20.0, 45.0),
                                       spacing_px=7.5).plans(torch.as_tensor(block, dtype=torch.float64), 2 + pushes)
                # a plan whose approach point is near the agent: walking to one across the table would sweep
                # the T aside at speed (copy-last 17-21 px per block near the goal), and the planner walks few
                near = torch.argsort((plans[:, 0] - torch.as_tensor(agent_pos)).norm(dim=-1))[:12]
                plan = plans[int(near[self.rng.integers(len(near))])].numpy()
            else:
                ang = self.rng.uniform(-np.pi, np.pi)
                plan = (agent_pos + self.rng.uniform(0.0, 30.0) * np.array([np.cos(ang), np.sin(ang)]))[None]
            # a little noise, as a planner's targets are never exact
            plan = plan + self.rng.normal(0.0, min(self.noise, 3.0), plan.shape)
            self._queue = [t for t in np.clip(plan, 0.0, 512.0) for _ in range(BLOCK_STEPS)]
        return self._queue.pop(0).astype(np.float32)

    def _block_target(self, agent_pos, block, toward_wall: bool = False) -> np.ndarray:
        """Hold the target for BLOCK_STEPS steps, then move it at most block_step px (noise included); with
        `toward_wall`, mostly toward a point past the block on the side of its nearest wall ("wallpush")."""
        if self._target is None:
            self._target, self._hold = agent_pos.astype(np.float64), 0
        if self._hold <= 0:
            if toward_wall and self.rng.random() < 0.75:
                aim = block[:2] + nearest_wall_normal(block[:2]) * self.rng.uniform(20.0, 120.0)
                aim = aim + self.rng.normal(0.0, 25.0, 2) - self._target
                u = aim / max(np.linalg.norm(aim), 1e-6)
            elif not toward_wall and self.rng.random() < 0.7:  # toward a point near the block, so moves push it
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


def nearest_wall_normal(point: np.ndarray) -> np.ndarray:
    """(2,) world px -> (2,) the unit vector from the point toward the nearest wall's face (outward)."""
    dists = np.array([point[0] - WALL_LOW, WALL_HIGH - point[0], point[1] - WALL_LOW, WALL_HIGH - point[1]])
    return np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])[int(np.argmin(dists))]
