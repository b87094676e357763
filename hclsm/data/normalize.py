"""Action normalisation: gym_pusht's [0, 512]^2 targets <-> the model's [-1, 1]^2."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch


@functools.lru_cache(maxsize=64)
def _bounds(low: tuple, high: tuple, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(low, high) as tensors on a device, made once: a host-to-device copy per call waits for the host
    and cannot be recorded in a CUDA graph (hclsm.planners.cuda_graph)."""
    return torch.tensor(low, dtype=dtype, device=device), torch.tensor(high, dtype=dtype, device=device)


@dataclass(frozen=True)
class ActionNormalizer:
    """Affine map of each action dimension from [low, high] to [-1, 1].

    `from_stats` takes the dataset's min/max (lerobot's meta/stats.json); `world()` is the
    fixed [0, 512] range of the PushT table. Values outside the range map outside [-1, 1]
    (planners clip in normalised space, where the bounds live).
    """

    low: tuple[float, float]
    high: tuple[float, float]

    def __post_init__(self):
        lo, hi = np.asarray(self.low, float), np.asarray(self.high, float)
        if lo.shape != (2,) or hi.shape != (2,) or not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError(f"ActionNormalizer needs finite 2-vectors, got low={self.low}, high={self.high}")
        if (hi - lo <= 1e-6).any():
            raise ValueError(f"ActionNormalizer range is empty: low={self.low}, high={self.high}")

    @classmethod
    def from_stats(cls, stats: dict) -> ActionNormalizer:
        lo, hi = np.asarray(stats["min"], float).reshape(-1), np.asarray(stats["max"], float).reshape(-1)
        return cls(tuple(map(float, lo)), tuple(map(float, hi)))

    @classmethod
    def world(cls) -> ActionNormalizer:
        return cls((0.0, 0.0), (512.0, 512.0))

    def _lohi(self, like):
        if isinstance(like, torch.Tensor):
            return _bounds(self.low, self.high, like.dtype, like.device)
        return np.asarray(self.low, dtype=np.float64), np.asarray(self.high, dtype=np.float64)

    def normalize(self, x):
        """(..., 2) world units -> (..., 2) in [-1, 1] over the data range. numpy or torch."""
        lo, hi = self._lohi(x)
        y = (x - lo) / (hi - lo) * 2.0 - 1.0
        return y.astype(np.float32) if isinstance(y, np.ndarray) else y

    def unnormalize(self, y):
        """(..., 2) in [-1, 1] -> world units."""
        lo, hi = self._lohi(y)
        return (y + 1.0) / 2.0 * (hi - lo) + lo

    def to_dict(self) -> dict:
        return {"low": list(self.low), "high": list(self.high)}

    @classmethod
    def from_dict(cls, d: dict) -> ActionNormalizer:
        return cls(tuple(d["low"]), tuple(d["high"]))
