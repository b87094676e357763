"""Relation graph: all-pairs edge MLP over [o_i; o_j; o_i - o_j; o_i * o_j] with edge gates.

Chunked over source nodes when N > chunk (same output, less peak memory). The gates are the
causal layer's edge probabilities when it provides them.
"""

from __future__ import annotations

import torch
from torch import nn


class RelationGraph(nn.Module):
    def __init__(self, d: int, chunk: int = 32):
        super().__init__()
        self.chunk = chunk
        self.edge = nn.Sequential(nn.Linear(4 * d, 2 * d), nn.GELU(), nn.Linear(2 * d, d))
        self.node = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d))

    def messages(self, o: torch.Tensor, gates: torch.Tensor, alive: torch.Tensor, src: slice) -> torch.Tensor:
        """Messages received by every node i from sources j in `src`: (B, N, d).

        Computes sum_j w_ji * edge([o_i; o_j; o_i - o_j; o_i * o_j]) without building the (B, N, n, 4d)
        concatenation: the first layer splits into a receiver term, a sender term (both per node) and
        a per-pair term on o_i * o_j; the second layer is linear, so it is applied after the weighted
        sum over senders. Same function as `messages_reference` (tests), 4-8x fewer FLOPs.
        """
        lin1, act, lin2 = self.edge
        Wi, Wj, Wd, Wp = lin1.weight.split(o.shape[-1], dim=1)  # each (2d, d)
        hi = torch.nn.functional.linear(o, Wi + Wd, lin1.bias)  # receiver: (B, N, 2d)
        hj = torch.nn.functional.linear(o[:, src], Wj - Wd)  # sender: (B, n, 2d)
        hp = torch.nn.functional.linear(o[:, :, None] * o[:, None, src], Wp)  # pair: (B, N, n, 2d)
        h = act(hp + hi[:, :, None] + hj[:, None])
        w = (gates[:, src].transpose(1, 2) * alive[:, None, src]).to(h.dtype)  # gate j -> i, (B, N, n)
        agg = torch.einsum("bijh,bij->bih", h, w)
        return torch.nn.functional.linear(agg, lin2.weight) + w.sum(2, keepdim=True) * lin2.bias

    def messages_reference(self, o: torch.Tensor, gates: torch.Tensor, alive: torch.Tensor, src: slice):
        """The edge MLP applied literally to every pair's concatenated features (tests, debugging)."""
        oi, oj = torch.broadcast_tensors(o[:, :, None], o[:, None, src])
        m = self.edge(torch.cat([oi, oj, oi - oj, oi * oj], -1))  # (B, N, n_src, d)
        w = gates[:, src].transpose(1, 2) * alive[:, None, src]
        return (w[..., None] * m).sum(2)

    def forward(self, o: torch.Tensor, gates: torch.Tensor, alive: torch.Tensor, chunked: bool | None = None):
        """o (B, N, d), gates (B, N, N) with gates[b, j, i] = strength of edge j -> i, alive (B, N) -> (B, N, d)."""
        N = o.shape[1]
        eye = torch.eye(N, device=o.device, dtype=gates.dtype)
        gates = gates * (1 - eye)  # no self-edges
        if chunked is None:
            chunked = N > self.chunk
        if not chunked:
            agg = self.messages(o, gates, alive, slice(0, N))
        else:
            agg = sum(self.messages(o, gates, alive, slice(s, min(s + self.chunk, N))) for s in range(0, N, self.chunk))
        return self.node(agg)
