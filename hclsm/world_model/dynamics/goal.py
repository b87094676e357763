"""L2: goal compression. K summary queries per step attend over steps <= t only (no future leak:
the paper summarised the whole clip and broadcast it to every step)."""

from __future__ import annotations

import torch
from torch import nn


class GoalCompressor(nn.Module):
    def __init__(self, d: int, heads: int, queries: int, layers: int):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(queries, d) * 0.02)
        self.attn = nn.ModuleList(nn.MultiheadAttention(d, heads, batch_first=True) for _ in range(layers))
        self.norm = nn.LayerNorm(d)
        self.out = nn.Linear(queries * d, d)

    def forward(self, x: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, T, d), valid (B, T) bool or None -> goal context (B, T, d); output t depends on the
        valid entries of x[:, :t+1] only (outputs at invalid steps are not meaningful)."""
        B, T, d = x.shape
        K = self.queries.shape[0]
        q = self.queries[None, None].expand(B, T, K, d).reshape(B, T * K, d)
        qt = torch.arange(T, device=x.device).repeat_interleave(K)  # step of each query
        blocked = torch.arange(T, device=x.device)[None, :] > qt[:, None]  # key s > t: future
        kv = self.norm(x)
        mask = blocked
        if valid is not None:
            # an invalid query step may see no valid key at all: let every query see its own step
            own = torch.arange(T, device=x.device)[None, :] == qt[:, None]
            mask = (blocked[None] | (~valid[:, None, :] & ~own[None])).repeat_interleave(self.attn[0].num_heads, 0)
        for attn in self.attn:
            q = q + attn(q, kv, kv, attn_mask=mask, need_weights=False)[0]
        return self.out(q.reshape(B, T, K * d))
