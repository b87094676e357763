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
# gym_pusht's walls are segments of radius 2 at x, y = 5 and 506 px: their faces on the table's side
WALL_LOW, WALL_HIGH = 7.0, 504.0
TEE_AREA = 2 * LENGTH * SCALE * SCALE - SCALE * SCALE  # px^2: the bar (120 x 30) and the stem below it (30 x 90)
# +1 if TEE_RECTS' corners run counter-clockwise (x right, y up), else -1: both rectangles turn the same way
_RECT_TURN = float(np.sign(np.sum(TEE_RECTS[0, :, 0] * np.roll(TEE_RECTS[0, :, 1], -1)
                                  - np.roll(TEE_RECTS[0, :, 0], -1) * TEE_RECTS[0, :, 1])))
# The T as two boxes in the block frame (centre, half size), px: the bar and the stem of TEE_RECTS
_BOXES = ((0.0, SCALE / 2, LENGTH * SCALE / 2, SCALE / 2), (0.0, SCALE * (1 + LENGTH) / 2, SCALE / 2, SCALE * (LENGTH - 1) / 2))
# The T's centroid in the block frame, px: its two boxes' centres weighted by their areas (the bar's 3,600 px^2 at
# y = 15, the stem's 2,700 at y = 75)
TEE_CENTROID = (0.0, sum(4 * hx * hy * cy for _, cy, hx, hy in _BOXES) / TEE_AREA)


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


def tee_in_view(pose, size: float = 512.0) -> float:
    """The fraction of the T's area (pose (3,) px) inside the rendered window [0, size]^2 (gym_pusht renders its
    512 px world, and its kinematic agent can push the T through a wall and off it): what an image shows of it."""
    from shapely.geometry import Polygon, box
    from shapely.ops import unary_union

    tee = unary_union([Polygon(p) for p in tee_polygons(pose)])
    return float(tee.intersection(box(0.0, 0.0, size, size)).area / tee.area)


def turned_about_centroid(pose: torch.Tensor, angle: torch.Tensor | float) -> torch.Tensor:
    """pose (..., 3) = (x, y, angle) px/rad -> the pose of the same T turned by `angle` rad about its centroid (the
    centroid stays where it is; the block frame's origin moves)."""
    c = torch.tensor([TEE_CENTROID], dtype=pose.dtype, device=pose.device)  # (1, 2)
    centre = from_block_frame(pose, c)[..., 0, :]
    theta = pose[..., 2:] + angle
    offset = from_block_frame(torch.cat([torch.zeros_like(centre), theta], -1), c)[..., 0, :]
    return torch.cat([centre - offset, theta], -1)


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


def _clipped_edge_area(edges: torch.Tensor, poly: torch.Tensor, sign: float, strict: bool) -> torch.Tensor:
    """Green's-theorem share of the edges' parts inside a convex polygon: edges (..., E, 2, 2) segments p -> q, poly
    (..., 4, 2) with orientation `sign` (+1 counter-clockwise) -> (...,) sum of cross(p', q') / 2 over each edge's
    part [p', q'] inside poly (Cyrus-Beck clipping). `strict`: an edge lying on poly's boundary counts as outside, so
    that an edge the two polygons share is counted once (the other polygon's pass counts it)."""
    p, d = edges[..., 0, :], edges[..., 1, :] - edges[..., 0, :]  # (..., E, 2)
    c = poly[..., None, :, :]  # (..., 1, 4, 2)
    e = torch.roll(c, -1, -2) - c  # poly's edges
    rel = p[..., :, None, :] - c  # (..., E, 4, 2)
    a = sign * (e[..., 0] * rel[..., 1] - e[..., 1] * rel[..., 0])  # inside half-plane k at t: a + t b >= 0
    b = sign * (e[..., 0] * d[..., None, 1] - e[..., 1] * d[..., None, 0])
    t = -a / torch.where(b == 0, torch.ones_like(b), b)
    lo = torch.where(b > 0, t, torch.zeros_like(t)).amax(-1).clamp(min=0.0)
    hi = torch.where(b < 0, t, torch.ones_like(t)).amin(-1).clamp(max=1.0)
    parallel_out = (b == 0) & ((a <= 0) if strict else (a < 0))  # parallel to an edge and outside it
    keep = (hi > lo) & ~parallel_out.any(-1)
    p0, p1 = p + lo[..., None] * d, p + hi[..., None] * d
    return torch.where(keep, (p0[..., 0] * p1[..., 1] - p1[..., 0] * p0[..., 1]) / 2, torch.zeros_like(lo)).sum(-1)


def tee_coverage(pose: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """pose (..., 3), goal (3,) px -> (...,) the fraction of the goal T that the T at `pose` covers, exactly as
    gym_pusht's reward measures it (intersection area / goal area, shapely polygons). Each T is two rectangles
    that do not overlap, so the intersection is the sum of four convex intersections, each the area inside
    both boundaries (Green's theorem on the edges clipped by the other rectangle). It replaced a 3 px point
    grid that was 0.006 optimistic and 0.014 off (std) near the goal, where P2's 0.95 is decided."""
    local = torch.as_tensor(TEE_RECTS, dtype=pose.dtype, device=pose.device)  # (2, 4, 2)
    mine = from_block_frame(pose, local.reshape(8, 2)).reshape(*pose.shape[:-1], 2, 4, 2)
    theirs = from_block_frame(goal.to(pose.dtype), local.reshape(8, 2)).reshape(*goal.shape[:-1], 2, 4, 2)
    theirs = theirs.expand(*mine.shape)
    sign = _RECT_TURN  # a constant: no device sync in the planner's hot path
    area = torch.zeros(pose.shape[:-1], dtype=pose.dtype, device=pose.device)
    for i in range(2):
        for j in range(2):
            a, b = mine[..., i, :, :], theirs[..., j, :, :]
            a_edges = torch.stack([a, torch.roll(a, -1, -2)], -2)  # (..., 4, 2, 2)
            b_edges = torch.stack([b, torch.roll(b, -1, -2)], -2)
            area = area + _clipped_edge_area(a_edges, b, sign, strict=False) + _clipped_edge_area(b_edges, a, sign, strict=True)
    return sign * area / TEE_AREA
