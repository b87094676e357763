"""L1: event detector (multi-scale frame differences + causal dilated conv) and a sparse transformer
that attends only over detected event steps (and the current one), strictly causal in time."""

from __future__ import annotations

import torch
from torch import nn

LAGS = (1, 2, 4)


def causal_taps(conv: nn.Conv1d, x: torch.Tensor, lag: int) -> torch.Tensor:
    """A kernel-2 causal Conv1d with dilation `lag` on x (B, T, d) -> (B, T, d_out): W1 x_t + W0 x_{t-lag} + b,
    zeros before the start. The same sum as conv1d over the left-padded (B, d, T) layout, as two matmuls:
    on the CPU PyTorch runs a dilated conv1d through a slow path (about 1 ms of a 3 ms dream step, batch 1)."""
    w = conv.weight
    prev = torch.nn.functional.pad(x, (0, 0, lag, 0))[:, : x.shape[1]]
    return torch.nn.functional.linear(x, w[:, :, 1], conv.bias) + torch.nn.functional.linear(prev, w[:, :, 0])


def lagged_differences(p: torch.Tensor) -> torch.Tensor:
    """p (B, T, d) -> |p_t - p_{t-k}| for k in LAGS, (B, T, 3d); steps before the start compare to p_0."""
    outs = []
    for k in LAGS:
        prev = torch.cat([p[:, :1].expand(-1, min(k, p.shape[1]), -1), p[:, :-k]], 1)[:, : p.shape[1]]
        outs.append((p - prev).abs())
    return torch.cat(outs, -1)


class EventDetector(nn.Module):
    """pooled (B, T, d) -> event logits (B, T); causal: output t sees inputs <= t."""

    def __init__(self, d: int):
        super().__init__()
        self.inp = nn.Linear(3 * d, d)
        self.conv1 = nn.Conv1d(d, d, 2, dilation=1)
        self.conv2 = nn.Conv1d(d, d, 2, dilation=2)
        self.out = nn.Linear(d, 1)

    def forward(self, pooled: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """pooled (B, T, d), valid (B, T) bool (True from some step on; None = all) -> logits (B, T).

        Rows with invalid leading steps compute what the valid steps alone would: before the first
        valid step the lag differences compare to it (as they compare to p_0), and the convolutions
        see zeros there (as in their causal zero padding)."""
        keep = None
        if valid is not None:
            first = valid.float().argmax(1)  # (B,) index of the first valid step
            p0 = pooled.gather(1, first[:, None, None].expand(-1, 1, pooled.shape[-1]))
            pooled = torch.where(valid[..., None], pooled, p0)
            keep = valid[..., None].to(pooled.dtype)  # (B, T, 1)

        def masked(x):
            return x if keep is None else x * keep

        x = masked(torch.nn.functional.gelu(self.inp(lagged_differences(pooled))))
        x = masked(x + torch.nn.functional.gelu(causal_taps(self.conv1, x, 1)))
        x = x + torch.nn.functional.gelu(causal_taps(self.conv2, x, 2))
        return self.out(x).squeeze(-1)


def causal_event_mask(event: torch.Tensor) -> torch.Tensor:
    """event (B, T) bool -> attention mask (B, T, T), True = may attend: key s <= t and (event_s or s == t).

    The diagonal is always allowed, so no row is ever fully masked (the paper's NaN).
    """
    T = event.shape[1]
    causal = torch.ones(T, T, dtype=torch.bool, device=event.device).tril()
    diag = torch.eye(T, dtype=torch.bool, device=event.device)
    return causal & (event[:, None, :] | diag)


class EventTransformer(nn.Module):
    def __init__(self, d: int, heads: int, layers: int):
        super().__init__()
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(d, heads, 2 * d, dropout=0.0, batch_first=True, norm_first=True)
            for _ in range(layers))

    def forward(self, x: torch.Tensor, event: torch.Tensor) -> torch.Tensor:
        """x (B, T, d), event (B, T) bool -> (B, T, d)."""
        heads = self.layers[0].self_attn.num_heads
        mask = (~causal_event_mask(event)).repeat_interleave(heads, 0)  # bool, True = blocked
        for layer in self.layers:
            x = layer(x, src_mask=mask)
        return x
