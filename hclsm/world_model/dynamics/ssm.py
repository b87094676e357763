"""L0: selective SSM block (shared across objects), sequence mode through `hclsm.kernels.selective_scan`,
recurrent mode through `selective_state_update`. Both compute the same function (tests)."""

from __future__ import annotations

import math

import torch
from torch import nn

from hclsm.kernels import ssm_scan


class SelectiveSSM(nn.Module):
    """u (tracks, T, d) -> (tracks, T, d) residual update; state (tracks, d_inner, S)."""

    def __init__(self, d: int, expand: int, d_state: int, use_reference: bool = False):
        super().__init__()
        di = expand * d
        self.d_inner, self.d_state, self.use_reference = di, d_state, use_reference
        self.norm = nn.LayerNorm(d)
        self.in_proj = nn.Linear(d, 2 * di)  # x and gate z
        self.dt_proj = nn.Linear(d, di)
        self.bc_proj = nn.Linear(d, 2 * d_state)
        self.out_proj = nn.Linear(di, d)
        # dt in [1e-3, 1e-1] at init (Mamba's range); A = -exp(A_log) with A_log = log(1..S)
        dt = torch.exp(torch.rand(di) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3))
        self.dt_proj.bias.data = dt + torch.log(-torch.expm1(-dt))  # inverse softplus
        self.A_log = nn.Parameter(torch.log(torch.arange(1, d_state + 1).float()).repeat(di, 1))
        self.D = nn.Parameter(torch.ones(di))
        nn.init.zeros_(self.out_proj.weight)
        nn.init.zeros_(self.out_proj.bias)

    def _inputs(self, u):
        v = self.norm(u)
        x, z = self.in_proj(v).chunk(2, -1)
        dt = torch.nn.functional.softplus(self.dt_proj(v).float())
        Bm, Cm = self.bc_proj(v).float().chunk(2, -1)
        return x, z, dt, Bm, Cm, -torch.exp(self.A_log.float())

    def initial_state(self, tracks: int, device) -> torch.Tensor:
        return torch.zeros(tracks, self.d_inner, self.d_state, device=device)

    def forward(self, u: torch.Tensor, h0: torch.Tensor | None = None):
        """Sequence mode: u (tracks, T, d) -> (out (tracks, T, d), last state)."""
        x, z, dt, Bm, Cm, A = self._inputs(u)
        scan = ssm_scan.selective_scan_ref if self.use_reference else ssm_scan.selective_scan
        y, h = scan(x.float(), dt, A, Bm, Cm, self.D.float(), h0, return_last_state=True)
        return self.out_proj((y * torch.nn.functional.silu(z.float())).to(u.dtype)), h

    def step(self, u: torch.Tensor, h: torch.Tensor, check_finite: bool = True):
        """Recurrent mode: u (tracks, d), h (tracks, d_inner, S) -> (out (tracks, d), h_next)."""
        x, z, dt, Bm, Cm, A = self._inputs(u)
        update = ssm_scan.selective_state_update_ref if self.use_reference else ssm_scan.selective_state_update
        y, h = update(h, x.float(), dt, A, Bm, Cm, self.D.float(), check_finite)
        return self.out_proj((y * torch.nn.functional.silu(z.float())).to(u.dtype)), h
