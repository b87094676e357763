"""PushT's T block geometry (pure numpy / torch: no simulator import), shared by masks, policies and costs."""

from __future__ import annotations

import functools

import numpy as np
import torch

SCALE, LENGTH = 30.0, 4.0
# The two rectangles of gym_pusht's T in the block frame, (2, 4, 2); corner order as gym_pusht's keypoints.
TEE_RECTS = np.array([
    [(-LENGTH * SCALE / 2, SCALE), (LENGTH * SCALE / 2, SCALE), (LENGTH * SCALE / 2, 0), (-LENGTH * SCALE / 2, 0)],
    [(-SCALE / 2, SCALE), (-SCALE / 2, LENGTH * SCALE), (SCALE / 2, LENGTH * SCALE), (SCALE / 2, SCALE)],
])
GOAL_POSE = np.array([256.0, 256.0, np.pi / 4])
# The T as two boxes in the block frame (centre, half size), px: the bar and the stem of TEE_RECTS
_BOXES = ((0.0, SCALE / 2, LENGTH * SCALE / 2, SCALE / 2), (0.0, SCALE * (1 + LENGTH) / 2, SCALE / 2, SCALE * (LENGTH - 1) / 2))


@functools.lru_cache(maxsize=None)
def _tee_local(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The (8, 2) keypoints in the block frame, copied to a device once (a copy per call would wait for
    the host, and could not be recorded in a CUDA graph)."""
    return torch.as_tensor(TEE_RECTS.reshape(8, 2), dtype=dtype, device=device)


def tee_keypoints(pose):
    """pose (..., 3) = (x, y, angle) in world px -> (..., 8, 2) corner keypoints. numpy or torch."""
    if isinstance(pose, torch.Tensor):
        return from_block_frame(pose, _tee_local(pose.dtype, pose.device))
    pose = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return TEE_RECTS.reshape(8, 2) @ np.swapaxes(rot, -1, -2) + pose[..., None, :2]


def tee_outline(pose: torch.Tensor, per_edge: int = 4) -> torch.Tensor:
    """pose (3,) = (x, y, angle) px -> (8 * per_edge, 2) points along the T's two rectangles' edges, corners
    included, at most 120 / per_edge px apart (torch)."""
    k = tee_keypoints(pose).reshape(2, 4, 2)
    nxt = k.roll(-1, dims=1)
    f = torch.arange(per_edge, dtype=pose.dtype, device=pose.device)[:, None, None, None] / per_edge  # (E,1,1,1)
    return (k + f * (nxt - k)).reshape(-1, 2)


def tee_polygons(pose) -> list[np.ndarray]:
    """World-frame vertices of the two rectangles, [(4, 2), (4, 2)] (numpy)."""
    k = tee_keypoints(np.asarray(pose, dtype=np.float64))
    return [k[:4], k[4:]]


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Angles (rad, any shape) wrapped to [-pi, pi): the difference of two poses' angles, the short way round."""
    return torch.remainder(angle + torch.pi, 2 * torch.pi) - torch.pi


def to_block_frame(block: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """block (..., 3) = (x, y, angle) px, points (..., P, 2) world px -> (..., P, 2) in the block's frame."""
    c, s = torch.cos(block[..., 2:3]), torch.sin(block[..., 2:3])  # (..., 1)
    d = points - block[..., None, :2]
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def from_block_frame(block: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
    """block (..., 3) = (x, y, angle) px, local (..., P, 2) or (P, 2) in the block's frame -> (..., P, 2) world px."""
    c, s = torch.cos(block[..., 2:3]), torch.sin(block[..., 2:3])  # (..., 1)
    world = torch.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]], -1)
    return world + block[..., None, :2]


def tee_nearest(local: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., 2) points in the block frame -> the nearest point of the T (..., 2) and the distance to it (...,)
    (px; the point itself and 0 inside the T)."""
    best_p = best_d = None
    for cx, cy, hx, hy in _BOXES:
        q = torch.stack([local[..., 0].clamp(cx - hx, cx + hx), local[..., 1].clamp(cy - hy, cy + hy)], -1)
        d = (local - q).norm(dim=-1)
        if best_d is None:
            best_p, best_d = q, d
        else:
            closer = d < best_d
            best_p, best_d = torch.where(closer[..., None], q, best_p), torch.minimum(d, best_d)
    return best_p, best_d


def tee_distance(local: torch.Tensor) -> torch.Tensor:
    """(..., 2) points in the block frame -> (...,) distance (px) to the T (0 inside it)."""
    return tee_nearest(local)[1]


@functools.lru_cache(maxsize=None)
def _tee_fill(spacing: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(P, 2) centres of a `spacing`-px grid's cells that lie inside the T, block frame (made once per device)."""
    xs = np.arange(-LENGTH * SCALE / 2 + spacing / 2, LENGTH * SCALE / 2, spacing)
    ys = np.arange(spacing / 2, LENGTH * SCALE, spacing)
    pts = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    inside = tee_nearest(torch.as_tensor(pts))[1] == 0
    return torch.as_tensor(pts[inside.numpy()], dtype=dtype, device=device)


def tee_coverage(pose: torch.Tensor, goal: torch.Tensor, spacing: float = 3.0) -> torch.Tensor:
    """pose (..., 3), goal (3,) px -> (...,) the fraction of the goal T that the T at `pose` covers, as gym_pusht's
    reward measures it (intersection area / goal area), from a `spacing`-px grid of points inside the T (both Ts
    have one area, so the fraction of the block's points inside the goal T is that ratio). At 3 px (700 points)
    it is 0.004 off on average and at most 0.04 (a shift below the grid's spacing moves no point across an edge)."""
    world = from_block_frame(pose, _tee_fill(spacing, pose.dtype, pose.device))  # (..., P, 2)
    return (tee_nearest(to_block_frame(goal, world))[1] == 0).to(pose.dtype).mean(-1)
