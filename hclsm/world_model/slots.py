"""Layer 2a: slot attention with an existence head, learned death and birth.

Softmax over slots (competition for tokens), then per-slot renormalisation over tokens
(weighted mean). Slots at t start from the dynamics' prediction for t (SAVi), so identity
persists by construction. No attention here is ever masked, so none can be fully masked.
"""

from __future__ import annotations

import torch
from torch import nn

from hclsm.config import HCLSMConfig


class SlotAttention(nn.Module):
    def __init__(self, cfg: HCLSMConfig):
        super().__init__()
        d = cfg.d_slot
        self.cfg = cfg
        self.init = nn.Parameter(torch.randn(1, cfg.n_slots, d) * 0.5)  # learned per-slot starts
        self.norm_in, self.norm_slot, self.norm_mlp = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.q, self.k, self.v = nn.Linear(d, d, bias=False), nn.Linear(d, d, bias=False), nn.Linear(d, d, bias=False)
        self.gru = nn.GRUCell(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, 2 * d), nn.GELU(), nn.Linear(2 * d, d))
        self.exist = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 1))
        self.birth = nn.Linear(d, d)
        self.scale = d ** -0.5

    def initial(self, batch: int) -> torch.Tensor:
        """(B, N, d) first-frame starts: the learned ones, plus noise while training when slot_init_noise > 0
        (identical starts for every image let one slot win every pixel; noise breaks the tie)."""
        init = self.init.expand(batch, -1, -1)
        if self.training and self.cfg.slot_init_noise > 0:
            init = init + self.cfg.slot_init_noise * torch.randn_like(init)
        return init

    def forward(self, tokens: torch.Tensor, slots: torch.Tensor, iters: int):
        """tokens (B, M, d), slots (B, N, d) -> slots (B, N, d), attn (B, N, M) (sums to 1 over N)."""
        B, N, d = slots.shape
        x = self.norm_in(tokens)
        k, v = self.k(x), self.v(x)
        attn = None
        for _ in range(iters):
            q = self.q(self.norm_slot(slots))
            logits = torch.einsum("bnd,bmd->bnm", q, k) * self.scale
            attn = logits.float().softmax(dim=1).to(logits.dtype)  # competition over slots
            w = attn / (attn.sum(-1, keepdim=True) + 1e-6)  # weighted mean over tokens
            upd = torch.einsum("bnm,bmd->bnd", w, v)
            slots = self.gru(upd.reshape(-1, d), slots.reshape(-1, d)).reshape(B, N, d)
            slots = slots + self.mlp(self.norm_mlp(slots))
        return slots, attn

    def alive_logits(self, slots: torch.Tensor) -> torch.Tensor:
        """(B, N, d) -> (B, N) existence logits."""
        return self.exist(slots).squeeze(-1)

    @torch.no_grad()
    def births(self, tokens: torch.Tensor, slots: torch.Tensor, attn: torch.Tensor, alive: torch.Tensor):
        """Give a dead slot to the token that no alive slot explains (residual > birth_threshold).

        tokens (B,M,d), slots (B,N,d), attn (B,N,M), alive (B,N) in [0,1] -> new slots (B,N,d), born (B,N) bool.
        """
        explained = (attn * alive[..., None]).sum(1)  # (B, M)
        residual = 1.0 - explained
        best_res, best_tok = residual.max(-1)
        dead = alive < self.cfg.alive_threshold
        candidate = (best_res > self.cfg.birth_threshold) & dead.any(-1)
        born = torch.zeros_like(dead)
        if candidate.any():
            slot_idx = torch.where(dead, alive, torch.full_like(alive, 2.0)).argmin(-1)  # least alive dead slot
            b = candidate.nonzero(as_tuple=True)[0]
            new = self.birth(tokens[b, best_tok[b]])
            slots = slots.clone()
            slots[b, slot_idx[b]] = new.to(slots.dtype)
            born[b, slot_idx[b]] = True
        return slots, born
