"""MPPI: like CEM, but the new mean is the softmax(-cost / temperature)-weighted average of all samples."""

from __future__ import annotations

import torch

from hclsm.planners.cem import CEM


class MPPI(CEM):
    def _update(self, a: torch.Tensor, costs: torch.Tensor, mean: torch.Tensor, std: torch.Tensor):
        finite = torch.isfinite(costs)
        c = torch.where(finite, costs, costs[finite].max() if finite.any() else torch.zeros_like(costs))
        c = (c - c.min()) / (c.max() - c.min() + 1e-8)  # scale-free temperature
        w = torch.softmax(-c / self.cfg.temperature, 0)
        new_mean = (w[:, None, None] * a).sum(0)
        var = (w[:, None, None] * (a - new_mean) ** 2).sum(0)
        return new_mean, var.sqrt().clamp_min(self.cfg.min_std)
