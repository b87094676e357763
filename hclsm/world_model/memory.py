"""Layer 5 hook: Hopfield episodic memory over pooled slot states (off by default: cfg.use_memory).

Read: softmax(beta * q K^T) V over stored keys; write: append (key, value) pairs, oldest out.
The full continual-learning version (EWC) is a separate piece of work; this is the hook the
dynamics read from when enabled, and it is not claimed as measured.
"""

from __future__ import annotations

import torch
from torch import nn


class HopfieldMemory(nn.Module):
    def __init__(self, d: int, size: int = 256, beta: float = 8.0):
        super().__init__()
        self.beta = beta
        self.q = nn.Linear(d, d)
        self.register_buffer("keys", torch.zeros(0, d))
        self.register_buffer("values", torch.zeros(0, d))
        self.size = size

    def read(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., d) -> retrieved (..., d); zeros while the memory is empty."""
        if self.keys.shape[0] == 0:
            return torch.zeros_like(x)
        att = (self.beta * self.q(x) @ self.keys.T.to(x.dtype)).softmax(-1)
        return att @ self.values.to(x.dtype)

    @torch.no_grad()
    def write(self, keys: torch.Tensor, values: torch.Tensor) -> None:
        self.keys = torch.cat([self.keys, keys.detach().float()])[-self.size:]
        self.values = torch.cat([self.values, values.detach().float()])[-self.size:]
