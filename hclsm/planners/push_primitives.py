"""Push primitives: candidate plans that walk the agent to a point of the T's outline and push it a set depth.

Why: near the goal, P2's last few percent of coverage take a push of a few px at the right point of the T.
CEM's random 60 px moves (16 samples x 3 iterations on the CPU) rarely contain one; in seed 1030 session
14's agent held the T at 0.89-0.90 true coverage from step 140 to 295 while the agent wandered beside it
without touching it, its reading within 1.2 px of the truth (2026-12-17, benchmarks/p2_replan_log.py). These plans are
proposals, not a policy: the MPC agent scores them with the same cost and models as CEM's candidates
(`hclsm.planners.mpc.WorldModelMPC`, `proposals`) and executes whichever plan scores best.
Searching this many plans finds the ones a learned model is most wrong about: P2 seeds 1000-1019 on this CPU
(2026-12-17), 2/20 with one block-dynamics fit, 7/20 with each plan scored by the worst of three fits
(hclsm.world_model.block_dynamics.EnsemblePath; session 14's agent: 3/20; README, session 15).

Each plan has H blocks of absolute targets (px):
    [approach, standoff, push, push, ...]
approach: `approach_px` behind first touch along the push direction; standoff: 2 px behind first touch
(the agent's centre where its disc meets the edge's line); push: the agent's centre `depth` px past it. Contact points lie every
`spacing_px` along the T's outer outline (block frame, `hclsm.geometry.TEE_RECTS`), each pushed along
its inward normal turned by each of `angles_deg`. Given the agent's position (`plans(..., agent=)`), a plan whose
straight walk to its approach point would hit the T starts with up to three waypoints round it (`detours`):
    [waypoint, ..., approach, standoff, push, ...], cut to H blocks.
P1 adds one plan to these (`reach_plan`): the walk to the goal image's agent position, round the T where it is in
the way.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch

from hclsm.geometry import LENGTH, SCALE, from_block_frame, tee_distance, to_block_frame

AGENT_RADIUS_PX = 15.0  # gym_pusht's agent circle


def _outline_edges() -> list[tuple[tuple[float, float], tuple[float, float], tuple[float, float]]]:
    """The T's outer outline in the block frame as (start, end, outward normal) edges: the bar (y in 0..30,
    x in -60..60) and the stem below it (x in -15..15, y in 30..120)."""
    w, s, h = LENGTH * SCALE / 2, SCALE / 2, LENGTH * SCALE  # 60, 15, 120
    return [((-w, 0.0), (w, 0.0), (0.0, -1.0)), ((w, 0.0), (w, SCALE), (1.0, 0.0)),
            ((w, SCALE), (s, SCALE), (0.0, 1.0)), ((s, SCALE), (s, h), (1.0, 0.0)),
            ((s, h), (-s, h), (0.0, 1.0)), ((-s, h), (-s, SCALE), (-1.0, 0.0)),
            ((-s, SCALE), (-w, SCALE), (0.0, 1.0)), ((-w, SCALE), (-w, 0.0), (-1.0, 0.0))]


@functools.lru_cache(maxsize=None)
def outline_contacts(spacing_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(C, 2) points along the T's outer outline, about spacing_px apart, half a spacing in from each corner,
    and their (C, 2) outward unit normals, in the block frame."""
    pts, nrm = [], []
    for a, b, n in _outline_edges():
        a, b = np.asarray(a), np.asarray(b)
        length = float(np.linalg.norm(b - a))
        k = max(1, int(round(length / spacing_px)))
        for f in (np.arange(k) + 0.5) / k:
            pts.append(a + f * (b - a))
            nrm.append(n)
    return np.asarray(pts), np.asarray(nrm, dtype=np.float64)


@dataclass(frozen=True)
class PushPrimitives:
    """push plans around a block pose; see the module docstring. depths_px: how far the agent's centre goes
    past first touch; angles_deg: the push direction's turn from the inward normal."""

    depths_px: tuple[float, ...] = (3.0, 8.0, 20.0)
    angles_deg: tuple[float, ...] = (-30.0, 0.0, 30.0)
    spacing_px: float = 15.0
    approach_px: float = 30.0
    detour: bool = True  # plans(agent=...): walk round the T where the straight way to a plan's start hits it

    def __post_init__(self):
        if not self.depths_px or not all(d > 0 for d in self.depths_px):
            raise ValueError(f"push depths must be > 0 px, got {self.depths_px}")
        if not self.spacing_px > 0 or not self.approach_px >= 0:
            raise ValueError(f"spacing_px must be > 0 and approach_px >= 0, got {self.spacing_px}, {self.approach_px}")

    def __len__(self) -> int:
        return len(self._local(3))

    @functools.lru_cache(maxsize=8)  # noqa: B019 (frozen dataclass: hashable, a handful of instances)
    def _local(self, horizon: int) -> np.ndarray:
        """(P, horizon, 2) plans in the block frame: every contact x angle x depth whose approach and standoff
        points leave the agent's disc clear of the T (a disc that starts inside the T is no push)."""
        pts, nrm = outline_contacts(self.spacing_px)
        ang = np.radians(np.asarray(self.angles_deg))
        c, s = np.cos(ang)[None, :, None], np.sin(ang)[None, :, None]
        inward = -nrm[:, None, :]  # (C, 1, 2)
        # push direction: the inward normal turned by each angle, (C, A, 2)
        u = np.concatenate([c * inward[..., :1] - s * inward[..., 1:], s * inward[..., :1] + c * inward[..., 1:]], -1)
        p = pts[:, None, :]
        d = np.asarray(self.depths_px)[None, None, :, None]  # (1, 1, D, 1)
        r = AGENT_RADIUS_PX
        # along a push turned by the angle the disc's centre first touches the edge's line r / cos(angle) from p
        touch = (r / c)[..., 0][..., None]  # (1, A, 1)
        approach = np.broadcast_to(p - u * (touch + self.approach_px), u.shape)[:, :, None].repeat(d.shape[2], 2)
        standoff = np.broadcast_to(p - u * (touch + 2.0), u.shape)[:, :, None].repeat(d.shape[2], 2)
        push = p[:, :, None] + u[:, :, None] * (d - touch[..., None])  # (C, A, D, 2)
        local = np.stack([approach, standoff] + [push] * (horizon - 2), -2).reshape(-1, horizon, 2)
        clear = tee_distance(torch.as_tensor(local[:, :2])).amin(1).numpy() >= r
        return local[clear]

    def plans(self, block: torch.Tensor, horizon: int, agent: torch.Tensor | None = None) -> torch.Tensor:
        """block (3,) px pose -> (P, horizon, 2) px absolute targets, P = len(self), clipped to the table
        [0, 512]. horizon >= 3 (approach, standoff, push); further blocks hold the push target. agent: (2,) px,
        the agent's present position: with `detour`, a plan whose straight walk to its approach point would hit
        the T walks round it (`detours`)."""
        if horizon < 3:
            raise ValueError(f"push primitives need a horizon of >= 3 blocks (approach, standoff, push), got {horizon}")
        local = torch.as_tensor(self._local(horizon), dtype=block.dtype, device=block.device)
        if agent is not None and self.detour:
            local = detours(local, to_block_frame(block, agent.to(block)[None])[0])
        world = from_block_frame(block, local.reshape(-1, 2)).reshape(local.shape)
        return world.clamp(0.0, 512.0)


# The T's centre of mass in its frame (bar 120 x 30 at y 0..30, stem 30 x 90 below it), and the radius round it that
# keeps the agent's disc off the T: its farthest point is 81 px away (the stem's bottom corners), plus the disc's
# 15 px and some margin for the PD controller's overshoot.
TEE_CENTROID = (0.0, (120 * 30 * 15 + 30 * 90 * 75) / (120 * 30 + 30 * 90))
DETOUR_RADIUS_PX = 110.0
DETOUR_STEP_DEG = 60.0  # the chord between two waypoints that far apart stays 95 px from the centre


def detours(local: torch.Tensor, agent: torch.Tensor) -> torch.Tensor:
    """(P, H, 2) plans and the agent's (2,) position, in the block frame -> the plans with each one whose straight
    walk from the agent to its approach point passes within the agent's radius of the T walking round it first:
    waypoints on a circle of DETOUR_RADIUS_PX about the T's centre, DETOUR_STEP_DEG apart, the short way round,
    then the plan's own blocks, cut to H.

    Why: in P2 seed 1002 (2026-12-18, benchmarks/p2_stall_probe.py) the agent stood on the far side of a T at
    0.905 coverage; all 241 plans it scored either touched nothing or hit the T on the way, so none raised the
    coverage, and it stayed there for the last 100 steps. P2's 50 seeds (CPU, README, session 17): 20/50 with
    detours against 19/50 without; with WorldModelMPC's success_blocks as well, 37/50, against 32/50 for
    success_blocks alone (14 seeds won, 9 lost: the detours' share is not established)."""
    H = local.shape[1]
    f = torch.linspace(0.0, 1.0, 16, dtype=local.dtype, device=local.device)[:, None]
    walk = agent + f[None] * (local[:, :1] - agent)  # (P, 16, 2) along the straight walk to the approach point
    blocked = tee_distance(walk).amin(1) < AGENT_RADIUS_PX
    c = torch.as_tensor(TEE_CENTROID, dtype=local.dtype, device=local.device)
    start = torch.atan2(agent[1] - c[1], agent[0] - c[0])
    goal = torch.atan2(local[:, 0, 1] - c[1], local[:, 0, 0] - c[0])
    turn = torch.remainder(goal - start + torch.pi, 2 * torch.pi) - torch.pi  # (P,) the short way round
    n = torch.ceil(turn.abs() / np.radians(DETOUR_STEP_DEG)).clamp(min=1).long()  # (P,) waypoints per plan
    # every plan's waypoints at once (one replan scores ~240 plans, ~190 of them detoured from behind the T), as
    # many as the longest way round needs: no read of n back from a GPU on the replan's path
    k = torch.arange(1, math.ceil(180.0 / DETOUR_STEP_DEG) + 1, dtype=local.dtype, device=local.device)
    a = start + turn[:, None] * k / n[:, None]  # (P, W) the waypoints' angles
    way = c + DETOUR_RADIUS_PX * torch.stack([torch.cos(a), torch.sin(a)], -1)  # (P, W, 2)
    # block j of a detoured plan: waypoint j while j < n, then the plan's own block j - n
    j = torch.arange(H, device=local.device)[None].expand(len(local), H)
    own = local.gather(1, (j - n[:, None]).clamp(min=0)[..., None].expand(-1, -1, 2))
    ways = way.gather(1, j.clamp(max=way.shape[1] - 1)[..., None].expand(-1, -1, 2))
    detoured = torch.where((j < n[:, None])[..., None], ways, own)
    return torch.where(blocked[:, None, None], detoured, local)


def reach_plan(block: torch.Tensor, target: torch.Tensor, horizon: int, agent: torch.Tensor) -> torch.Tensor:
    """block (3,) px pose, target and agent (2,) px -> (1, horizon, 2) px: every block's target `target`, with
    `detours`' waypoints first where the straight walk there from `agent` would hit the T. P1's last move: its goal
    puts the agent somewhere, often beside the T it has just pushed, and the push plans end inside the T's outline."""
    local = to_block_frame(block, target.to(block)[None]).expand(horizon, 2)[None]
    local = detours(local, to_block_frame(block, agent.to(block)[None])[0])
    return from_block_frame(block, local.reshape(-1, 2)).reshape(local.shape).clamp(0.0, 512.0)
