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


@functools.lru_cache(maxsize=None)
def _tee_local(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The (8, 2) keypoints in the block frame, copied to a device once (a copy per call would wait for
    the host, and could not be recorded in a CUDA graph)."""
    return torch.as_tensor(TEE_RECTS.reshape(8, 2), dtype=dtype, device=device)


def tee_keypoints(pose):
    """pose (..., 3) = (x, y, angle) in world px -> (..., 8, 2) corner keypoints. numpy or torch."""
    if isinstance(pose, torch.Tensor):
        local = _tee_local(pose.dtype, pose.device)
        c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
        rot = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # (..., 2, 2)
        return local @ rot.transpose(-1, -2) + pose[..., None, :2]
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
