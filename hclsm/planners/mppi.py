"""MPPI: like CEM, but the new mean is the softmax(-cost / temperature)-weighted average of all samples."""

from __future__ import annotations

import torch

from hclsm.planners.cem import CEM


class MPPI(CEM):
    def _update(self, a: torch.Tensor, costs: torch.Tensor, mean: torch.Tensor, std: torch.Tensor):
        # non-finite costs count as the worst finite one; written without boolean indexing or .any(),
        # which wait for the GPU
        finite = torch.isfinite(costs)
        worst = torch.where(finite, costs, torch.full_like(costs, -torch.inf)).max()
        c = torch.where(finite, costs, torch.where(torch.isfinite(worst), worst, torch.zeros_like(worst)))
        c = (c - c.min()) / (c.max() - c.min() + 1e-8)  # scale-free temperature
        w = torch.softmax(-c / self.cfg.temperature, 0)
        new_mean = (w[:, None, None] * a).sum(0)
        var = (w[:, None, None] * (a - new_mean) ** 2).sum(0)
        return new_mean, var.sqrt().clamp_min(self.cfg.min_std)
