"""Layer 4: causal adjacency between slots, learned from data.

Edge probabilities p[b, j, i] (j -> i) come from an MLP on the pair's features, so the graph
follows objects whatever slot index they took. Training samples relaxed Bernoulli (Gumbel)
edges that gate the relation graph's messages, so the graph is shaped by prediction error;
an L1 term keeps it sparse and NOTEARS h(A) = tr(exp(A * A)) - N, under an augmented
Lagrangian whose multiplier the trainer updates (`update_multiplier`), keeps it acyclic.
"""

from __future__ import annotations

import torch
from torch import nn


def notears(adj: torch.Tensor) -> torch.Tensor:
    """h(A) = tr(exp(A o A)) - N for (..., N, N); 0 iff the weighted graph is a DAG."""
    n = adj.shape[-1]
    return torch.linalg.matrix_exp((adj * adj).float()).diagonal(dim1=-2, dim2=-1).sum(-1) - n


class CausalGraph(nn.Module):
    def __init__(self, d: int, tau: float = 0.5):
        super().__init__()
        self.tau = tau
        self.score = nn.Sequential(nn.Linear(2 * d, d), nn.GELU(), nn.Linear(d, 1))
        nn.init.constant_(self.score[-1].bias, 0.0)  # edges start half open: messages must flow to learn
        # augmented Lagrangian state (updated by the trainer, saved in checkpoints)
        self.register_buffer("alpha", torch.zeros(()))
        self.register_buffer("rho", torch.full((), 0.1))

    def probs(self, o: torch.Tensor) -> torch.Tensor:
        """o (B, N, d) -> p (B, N, N), p[b, j, i] = P(edge j -> i), zero diagonal."""
        N, d = o.shape[1:]
        # score(cat(src, dst)): the first layer is split into per-node source and destination terms
        # (no (B, N, N, 2d) concatenation); same function as the literal MLP (tests)
        lin1, act, lin2 = self.score
        Ws, Wd = lin1.weight.split(d, dim=1)
        hs = torch.nn.functional.linear(o, Ws, lin1.bias)[:, :, None]  # (B, N, 1, d): source j
        hd = torch.nn.functional.linear(o, Wd)[:, None]  # (B, 1, N, d): destination i
        p = torch.sigmoid(lin2(act(hs + hd)).squeeze(-1).float())
        return p * (1 - torch.eye(N, device=o.device))

    def sample(self, p: torch.Tensor) -> torch.Tensor:
        """Relaxed Bernoulli edges in training, the probabilities themselves otherwise."""
        if not self.training:
            return p
        u = torch.rand_like(p).clamp(1e-6, 1 - 1e-6)
        logit = torch.log(p.clamp_min(1e-6)) - torch.log1p(-p.clamp_max(1 - 1e-6))
        return torch.sigmoid((logit + torch.log(u) - torch.log1p(-u)) / self.tau)

    def loss(self, p: torch.Tensor, w_l1: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(L1 + augmented-Lagrangian NOTEARS term, mean h) for edge probabilities p (B, N, N)."""
        h = notears(p).mean()
        return w_l1 * p.mean() + self.alpha * h + 0.5 * self.rho * h * h, h.detach()

    @torch.no_grad()
    def update_multiplier(self, h: float, rho_growth: float = 1.05, rho_max: float = 1e3) -> None:
        """Dual ascent alpha += rho * h, rho grows while the constraint stays violated."""
        self.alpha += self.rho * h
        if h > 1e-3:
            self.rho.copy_(torch.clamp(self.rho * rho_growth, max=rho_max))
