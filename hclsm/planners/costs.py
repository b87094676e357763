"""Planning costs over imagined trajectories. Each takes the model's outputs, never the simulator.

- `slot_set_distance`: goal distance between slot sets, invariant to slot order (exact minimum over
  permutations for N <= 7 slots, else a Sinkhorn soft matching), weighted by the goal's alive slots.
- `pose_distance`: mean T-keypoint distance (px) between predicted and goal block poses; `pose_angle_distance`
  adds a term linear in the angle error, which the keypoint distance is flat in near 180 deg.
- `GoalCost`: P1 (reach a goal image): slot-set + agent position + block keypoint terms at the final state.
- `p1_cost`, `GoalStateCost`: P1 on the agent and block dynamics alone: P1's own distance (position error per
  20 px + angle error per pi/9) at every imagined step, the best step, a bonus where it passes P1's test.
- `p2_cost`: the P2 score of a trajectory from its keypoint distances and coverages: its best step.
- `TaskCost`: P2 (push the T onto its target) on the model: `p2_cost` of the predicted block pose and
  of the coverage the reward head implies, plus an approach term (reach the block before pushing it).
- Both can read the agent from an `agent_path` (the agent's own dynamics on the imagined actions) instead
  of the agent head, shift the block by the pose head's error on the present (`pose_offset`), and hold an
  untouched block still (`contact_gate`, `gated_pose`); or take the block from a `block_path` (the learned
  contact dynamics on that agent path) instead of the pose head.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from hclsm.geometry import GOAL_POSE, tee_coverage, tee_keypoints, tee_outline, wrap_angle


@functools.lru_cache(maxsize=None)
def _perms(n: int, device: torch.device) -> torch.Tensor:
    """(n!, n) permutations, made once per device (no host copy per cost call)."""
    return torch.tensor(list(itertools.permutations(range(n))), device=device)


def slot_set_distance(slots: torch.Tensor, goal: torch.Tensor, goal_alive: torch.Tensor) -> torch.Tensor:
    """slots (K, N, d), goal (N, d), goal_alive (N,) -> (K,) min over matchings of weighted mean sq. distance."""
    z, g = F.layer_norm(slots.float(), slots.shape[-1:]), F.layer_norm(goal.float(), goal.shape[-1:])
    cost = torch.cdist(z, g[None].expand(z.shape[0], -1, -1)) ** 2 / z.shape[-1]  # (K, N_cand, N_goal)
    w = goal_alive.float() / (goal_alive.float().sum() + 1e-6)
    N = slots.shape[1]
    if N <= 7:
        P = _perms(N, slots.device)  # (P, N): goal slot j is matched to candidate slot P[:, j]
        c = cost[:, P, torch.arange(N, device=slots.device)]  # (K, P, N)
        return (c * w).sum(-1).min(-1).values
    # Sinkhorn for larger sets: soft assignment, then the expected cost
    logk = -cost / 0.05
    for _ in range(20):
        logk = logk - logk.logsumexp(1, keepdim=True)
        logk = logk - logk.logsumexp(2, keepdim=True)
    return ((logk.exp() * cost).sum(1) * w).sum(-1)


def pose_to_world(pose4: torch.Tensor) -> torch.Tensor:
    """Model pose (..., 4) = (x/256-1, y/256-1, cos, sin) -> (..., 3) = (x, y, angle) in px."""
    xy = (pose4[..., :2] + 1.0) * 256.0
    return torch.cat([xy, torch.atan2(pose4[..., 3], pose4[..., 2])[..., None]], -1)


def contact_gate(agent_px: torch.Tensor, block_now: torch.Tensor, radius_px: float, soft_px: float = 5.0) -> torch.Tensor:
    """agent_px (K, H, 2) imagined agent path, block_now (3,) px -> (K, H) in (0, 1): about 1 from the first
    step at which the path has come within radius_px of the T's outline, about 0 before (a block nobody has
    touched has not moved)."""
    pts = tee_outline(block_now.to(agent_px.dtype))  # (P, 2)
    d = (agent_px[:, :, None] - pts).norm(dim=-1).amin(-1)  # (K, H)
    return torch.sigmoid((radius_px - d.cummin(1).values) / soft_px)


def gated_pose(pose: torch.Tensor, block_now: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
    """Imagined poses (..., 3) moved back toward block_now (3,) px: block_now + gate * (pose - block_now),
    the angle difference wrapped to (-pi, pi]."""
    d = pose - block_now
    d = torch.cat([d[..., :2], wrap_angle(d[..., 2:])], -1)
    return block_now + gate[..., None] * d


def pose_distance(pose: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Mean keypoint distance (px): pose (..., 3), goal (3,) or broadcastable -> (...)."""
    return (tee_keypoints(pose) - tee_keypoints(goal)).norm(dim=-1).mean(-1)


def pose_angle_distance(pose: torch.Tensor, goal: torch.Tensor, px_per_rad: float) -> torch.Tensor:
    """pose_distance plus px_per_rad times the angle error (rad, wrapped to [0, pi]): pose (..., 3), goal (3,)."""
    d = pose_distance(pose, goal)
    if px_per_rad:
        d = d + px_per_rad * wrap_angle(pose[..., 2] - goal[..., 2]).abs()
    return d


@dataclass
class GoalCost:
    """P1 cost: reach the state shown in a goal image (encoded once with model.observe)."""

    model: object
    goal_slots: torch.Tensor  # (N, d)
    goal_alive: torch.Tensor  # (N,)
    goal_agent: torch.Tensor  # (2,) normalised
    goal_pose: torch.Tensor  # (3,) px, predicted from the goal image
    w_slots: float = 1.0
    # P1's success test weighs the agent's position error (px) like the block's, and at 1.0 this term (squared,
    # normalised units: 100 px = 0.15) was a tenth of the pose term's (100 px = 2). With relative targets (20 px),
    # 10 val20 pairs, CEM 64 x 3, the shipped model (2026-12-15, CPU): final distance 8.88 at 1.0, 6.79 at 30.
    w_agent: float = 30.0
    w_pose: float = 0.02  # per px of keypoint distance
    # (2,) normalised: observed agent position minus the agent head's reading of the current state, added to
    # every imagined reading, so the head's error on the present (15 px on val20) does not count as distance
    agent_offset: torch.Tensor | None = None
    # (3,) px, px, rad: the same for the block pose, from a better reading of the present frame than the pose
    # head's (hclsm.world_model.state_reader), so the head's error on the present does not count either
    pose_offset: torch.Tensor | None = None
    # (K, H, 2) normalised actions -> (K, H, 2) normalised agent positions, in place of the agent head and
    # agent_offset when given: hclsm.world_model.agent_dynamics.AgentPath. Use a dataclass of tensors like it,
    # not a closure: a CUDA graph (hclsm.planners.cuda_graph) swaps in a new cost's tensors, not its closures
    agent_path: Callable | None = None
    # with agent_path and block_now ((3,) px, the block's present pose): imagined block poses count as moved
    # only once the agent path has come within contact_px of the T (contact_gate); the pose head's imagined
    # motion of a block the agent never reaches is the model's error, and planners chased it
    block_now: torch.Tensor | None = None
    contact_px: float | None = None
    # with agent_path: (K, H, 2) px agent path and actions -> (K, H, 3) px block poses, in place of the pose head
    # (and of pose_offset and the gate): hclsm.world_model.block_dynamics.BlockPath, a dataclass like AgentPath
    block_path: Callable | None = None

    def __call__(self, traj) -> torch.Tensor:
        last = traj.slots[:, -1], traj.alive[:, -1]
        c = self.w_slots * slot_set_distance(last[0], self.goal_slots, self.goal_alive)
        path = agent_path_of(self, traj)
        agent = imagined_agent(self, traj, path)
        c = c + self.w_agent * ((agent - self.goal_agent) ** 2).sum(-1)
        pose = imagined_pose(self, traj, path)
        if pose.dim() == 4:  # an ensemble's (M, K, H, 3): the members' mean pose
            pose = pose.mean(0)
        return c + self.w_pose * pose_distance(pose[:, -1], self.goal_pose)


def agent_path_of(cost, traj) -> torch.Tensor | None:
    """(K, H, 2) normalised agent positions along `traj` from cost.agent_path, or None without one. Rolled once
    per cost call: both the agent and the pose term read it."""
    return None if cost.agent_path is None else cost.agent_path(traj.actions)


def imagined_agent(cost, traj, path: torch.Tensor | None) -> torch.Tensor:
    """(K, 2) normalised agent position at the end of `traj`: the end of `path` (agent_path_of) when there is
    one, else the agent head's reading shifted by cost.agent_offset (if any)."""
    if path is not None:
        return path[:, -1]
    agent = cost.model.agent_position(traj)[:, -1]
    return agent if cost.agent_offset is None else agent + cost.agent_offset


def imagined_pose(cost, traj, path: torch.Tensor | None) -> torch.Tensor:
    """(K, H, 3) px block poses along `traj` ((M, K, H, 3) from an ensemble's block path, EnsemblePath):
    cost.block_path's on the agent `path` when there are both, else the
    pose head's, shifted by cost.pose_offset (if any), and gated by contact (`contact_gate`) when the cost has
    contact_px and block_now and there is a `path`."""
    if cost.block_path is not None and path is not None:
        n = cost.model.normalizer
        return cost.block_path(n.unnormalize(path), n.unnormalize(traj.actions))
    pose = pose_to_world(cost.model.block_pose(traj))
    if cost.pose_offset is not None:
        pose = pose + cost.pose_offset
    if cost.contact_px is not None and path is not None and cost.block_now is not None:
        agent_px = cost.model.normalizer.unnormalize(path)
        pose = gated_pose(pose, cost.block_now, contact_gate(agent_px, cost.block_now, cost.contact_px))
    return pose


@dataclass
class PlannedActions:
    """The planned actions alone, (K, H, 2) normalised: the trajectory a cost gets in place of the world model's
    imagined one when it reads nothing else (`reads_imagination` False), so the planner need not imagine."""

    actions: torch.Tensor


SUCCESS_COVERAGE = 0.95  # gym_pusht's success_threshold; its reward is coverage / 0.95 clipped to 1


def p2_cost(kp_dist: torch.Tensor, coverage: torch.Tensor, success: float = SUCCESS_COVERAGE) -> torch.Tensor:
    """(K, L) mean keypoint distance to the goal (px) and coverage -> (K,) cost of each trajectory.

    Per step: distance per 50 px, minus twice the coverage, minus 10 once coverage passes `success` (P2's
    0.95; a planner on a model that is not exact may ask its predictions for more).
    A trajectory scores its *best* step, since P2 succeeds at the first step past 0.95 and a plan
    that gets there and drifts off has done its job; its last step adds a tenth so that, among plans
    that peak alike, the one that stays near the goal wins. With exact simulator copies this and a
    horizon-mean cost both solve P2 seeds 1000-1003 (benchmarks/results/oracle_p2.md).
    """
    step = kp_dist / 50.0 - 2.0 * coverage - 10.0 * (coverage > success).to(kp_dist.dtype)
    return step.min(1).values + 0.1 * step[:, -1]


# (M, K) member scores -> (K,) plan scores. median: the middle member's (of an even count, the worse middle one)
ENSEMBLE_SCORES = {"worst": lambda s: s.amax(0), "mean": lambda s: s.mean(0),
                   "median": lambda s: s.sort(0).values[s.shape[0] // 2]}


@dataclass
class TaskCost:
    """P2 cost on imagined trajectories: `p2_cost` plus an approach term (agent to block, px / 256).
    agent_offset, pose_offset, agent_path, block_path: as GoalCost's; with a block path the coverage is that of
    its poses (hclsm.geometry.tee_coverage), not the reward head's."""

    model: object
    goal_pose: torch.Tensor = None  # (3,) px
    w_approach: float = 0.5
    agent_offset: torch.Tensor | None = None  # (2,) normalised
    pose_offset: torch.Tensor | None = None  # (3,) px, px, rad
    agent_path: Callable | None = None
    block_now: torch.Tensor | None = None
    contact_px: float | None = None
    block_path: Callable | None = None
    # the predicted coverage that earns p2_cost's success bonus: P2's 0.95, or more as a margin for the model's error
    success_coverage: float = SUCCESS_COVERAGE
    # px of distance per rad of the T's angle error, added to the mean keypoint distance (pose_angle_distance).
    # Why: the keypoint distance is flat in the angle where the T is turned about 180 deg from the goal (each
    # keypoint's distance goes as sin(error / 2)), so there no push looks like progress. In P2 seed 1017 the agent
    # circled a T 70 px off for 90 steps while the best of its ~240 push plans was predicted to gain 1 px. Off in
    # P2 by default: 30 solved 5 of seeds 1000-1019 against 7 with 0 (2026-12-18, README, session 16)
    angle_px_per_rad: float = 0.0
    # how an ensemble's members' scores (EnsemblePath) make a plan's: "worst" (a plan is good only if every fit
    # says so), "median" or "mean" (ENSEMBLE_SCORES)
    ensemble: str = "worst"

    def __post_init__(self):
        if self.ensemble not in ENSEMBLE_SCORES:
            raise ValueError(f"ensemble must be one of {sorted(ENSEMBLE_SCORES)}, got {self.ensemble!r}")
        if self.goal_pose is None:
            self.goal_pose = torch.tensor(GOAL_POSE, dtype=torch.float32)

    @property
    def reads_imagination(self) -> bool:
        """False with both an agent path and a block path: then the cost reads only the trajectory's actions
        (agent and block come from their own dynamics, coverage from the poses' geometry), and the planner can
        give it PlannedActions instead of rolling the world model (CPU: 311 of a 16 x 25 replan iteration's
        ~330 ms, 2026-12-15)."""
        return self.block_path is None or self.agent_path is None

    def __call__(self, traj) -> torch.Tensor:
        path = agent_path_of(self, traj)
        pose = imagined_pose(self, traj, path)  # (K, H, 3)
        goal = self.goal_pose.to(pose.device)
        dist = pose_angle_distance(pose, goal, self.angle_px_per_rad)  # (K, H)
        if self.block_path is not None and path is not None:  # the coverage of the poses the block path rolled
            coverage = tee_coverage(pose, goal)
        else:  # the reward head predicts coverage / 0.95 of the imagined slots
            coverage = SUCCESS_COVERAGE * self.model.reward(traj)
        agent = imagined_agent(self, traj, path)
        approach = (self.model.normalizer.unnormalize(agent) - pose[..., -1, :2]).norm(dim=-1) / 256.0  # px / 256
        score = p2_cost(dist.flatten(0, -2), coverage.flatten(0, -2), self.success_coverage).view(dist.shape[:-1])
        score = score + self.w_approach * approach
        # an ensemble's (M, K) (hclsm.world_model.block_dynamics.EnsemblePath): one score per plan
        return ENSEMBLE_SCORES[self.ensemble](score) if score.dim() == 2 else score


# P1's success test (hclsm.eval.protocols.P1_POS_TOL, P1_ANGLE_TOL): the (agent xy, block xy) 4-vector within 20 px
# of the goal's and the block's angle within pi/9; a test checks these match the protocol's
P1_POS_PX, P1_ANGLE_RAD = 20.0, math.pi / 9


def p1_cost(agent_px: torch.Tensor, block_px: torch.Tensor, angle: torch.Tensor, margin: float = 1.0,
            agent_weight: float = 1.0, steps_left: torch.Tensor | None = None) -> torch.Tensor:
    """(K, L) agent and block position errors (px) and angle error (rad, >= 0) -> (K,) cost of each trajectory.

    Per step: P1's distance (hclsm.eval.protocols.p1_distance: the (agent, block) 4-vector's norm / 20 px +
    angle / (pi / 9)) with the agent's error weighed by `agent_weight`, minus 10 where P1's own test passes with
    `margin` times its tolerances (a planner on a model that is not exact may ask for less than the test's 20 px
    and 20 deg). The trajectory scores its best step plus a tenth of its last, as p2_cost: P1 succeeds at the first
    step that passes, and among plans that get there alike the one that stays wins.

    steps_left: a 0-dim integer tensor, the env steps the episode's budget has left (step j of the plan is the
    budget's if j < steps_left): only those steps count, and the last of them is the "last". A tensor, not an int,
    so that a CUDA graph recorded at one replan reads the next replan's (hclsm.planners.cuda_graph)."""
    pos = torch.hypot(agent_px, block_px)
    ok = (pos < margin * P1_POS_PX) & (angle < margin * P1_ANGLE_RAD)
    step = torch.hypot(agent_weight * agent_px, block_px) / P1_POS_PX + angle / P1_ANGLE_RAD - 10.0 * ok.to(pos.dtype)
    if steps_left is None:
        return step.min(1).values + 0.1 * step[:, -1]
    length = step.shape[1]
    left = steps_left.to(step.device).clamp(1, length)  # at least the next step counts, at most the plan's length
    within = torch.arange(length, device=step.device) < left
    last = step.index_select(1, (left - 1).reshape(1))[:, 0]
    return step.masked_fill(~within, float("inf")).min(1).values + 0.1 * last


@dataclass
class GoalStateCost:
    """P1 cost on the agent and block dynamics alone, no slots and no imagining: `p1_cost` of the agent path
    (hclsm.world_model.agent_dynamics.AgentPath) and the block poses rolled along it (BlockPath, or an
    EnsemblePath scored member by member and combined by `ensemble`, as TaskCost), against the goal image's
    agent position and block pose as the state reader reads them.

    Why: GoalCost scores the final imagined state only, so a plan that passes through the goal and drifts off
    scores as badly as one that never got there, and its slot term needs the world model to imagine every
    candidate (2.7 s per 64 x 3 replan on this CPU, session 14), which ruled out P2's push plans and larger searches.
    P1's 50 val20 pairs on this CPU (2026-12-18, README, session 18): 20/50 with GoalCost (64 x 3), 39/50 with this
    cost (16 x 3), 41/50 at the protocol's 300 x 30; 38/50 on 50 held-out pairs, where GoalCost solves 22."""

    model: object
    goal_agent: torch.Tensor  # (2,) px
    goal_pose: torch.Tensor  # (3,) px
    agent_path: Callable
    block_path: Callable
    block_now: torch.Tensor | None = None  # (3,) px, the block's present pose (push plans are built round it)
    # what the imagined errors must be within, as a fraction of P1's tolerances, to earn the success bonus
    success_margin: float = 1.0
    # the agent's share of the distance outside the success test. Why below 1: the agent walks to its goal in a few
    # blocks once the T is placed, but a plan that walks there first must come back to push; at 1, in pair 31 the
    # agent stood at its goal 200 px from a T it had still to turn (CPU, 2026-12-18, README, session 18)
    agent_weight: float = 1.0
    ensemble: str = "worst"
    # env steps left in the episode's budget from the plan's first step (p1_cost's steps_left), or None: all count
    steps_left: torch.Tensor | None = None
    reads_imagination = False  # the cost reads only the trajectory's actions: the planner gives it PlannedActions

    def __post_init__(self):
        if self.ensemble not in ENSEMBLE_SCORES:
            raise ValueError(f"ensemble must be one of {sorted(ENSEMBLE_SCORES)}, got {self.ensemble!r}")
        if not 0 < self.success_margin <= 2:
            raise ValueError(f"success_margin must be in (0, 2], got {self.success_margin}")
        if not 0 <= self.agent_weight <= 1:
            raise ValueError(f"agent_weight must be in [0, 1], got {self.agent_weight}")

    def __call__(self, traj) -> torch.Tensor:
        n = self.model.normalizer
        agent = n.unnormalize(self.agent_path(traj.actions))  # (K, H, 2) px
        pose = self.block_path(agent, n.unnormalize(traj.actions))  # (K, H, 3) or (M, K, H, 3) px
        goal_agent, goal = self.goal_agent.to(pose), self.goal_pose.to(pose)
        agent_err = (agent - goal_agent).norm(dim=-1).expand(pose.shape[:-1])  # (K, H) or (M, K, H)
        block_err = (pose[..., :2] - goal[:2]).norm(dim=-1)
        angle = wrap_angle(pose[..., 2] - goal[2]).abs()
        score = p1_cost(agent_err.flatten(0, -2), block_err.flatten(0, -2), angle.flatten(0, -2), self.success_margin,
                        self.agent_weight, self.steps_left).view(block_err.shape[:-1])
        return ENSEMBLE_SCORES[self.ensemble](score) if score.dim() == 2 else score
