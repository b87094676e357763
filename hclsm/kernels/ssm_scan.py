"""Selective SSM scan (Mamba-style, diagonal A), a plain reference and a fast path with the same signature.

Per track (tracks = batch x objects), with x_t, dt_t in R^D, B_t, C_t in R^S, A in R^{D x S} (< 0):

    h_t = exp(dt_t[:, None] * A) * h_{t-1} + (dt_t[:, None] * B_t[None, :]) * x_t[:, None]     (D, S)
    y_t = h_t @ C_t + D * x_t                                                                   (D,)

`selective_scan_ref` is the sequential loop the tests compare against. `selective_scan` is
the one the model calls: on CUDA the Triton forward/backward kernels of `ssm_triton`; on CPU a
log2(T)-step associative (Hillis-Steele) scan in PyTorch, exact (no division by cumulative
products, so no underflow), fp32 state, differentiable by autograd. `selective_state_update`
is one recurrent step (imagination, planning): a fused Triton kernel on CUDA when no gradient is
needed, else `selective_state_update_ref`, the plain PyTorch step with the same signature.
"""

from __future__ import annotations

import os

import torch

DT_NOT_FINITE = "dt contains NaN or inf: the step sizes must be finite (softplus of a finite input)"


def _check(x, dt, A, B, C, D, h0, check_finite: bool = True):
    if x.dim() != 3 or dt.shape != x.shape:
        raise ValueError(f"x and dt must both be (tracks, T, D); got x {tuple(x.shape)}, dt {tuple(dt.shape)}")
    n, T, d = x.shape
    if A.dim() != 2 or A.shape[0] != d:
        raise ValueError(f"A must be (D, S) with D={d}; got {tuple(A.shape)}")
    s = A.shape[1]
    for name, t in (("B", B), ("C", C)):
        if t.shape != (n, T, s):
            raise ValueError(f"{name} must be (tracks, T, S) = {(n, T, s)}; got {tuple(t.shape)}")
    if D is not None and D.shape != (d,):
        raise ValueError(f"D must be (D,) = ({d},); got {tuple(D.shape)}")
    if h0 is not None and h0.shape != (n, d, s):
        raise ValueError(f"h0 must be (tracks, D, S) = {(n, d, s)}; got {tuple(h0.shape)}")
    if check_finite and not torch.isfinite(dt).all():
        raise ValueError(DT_NOT_FINITE)


def selective_scan_ref(x, dt, A, B, C, D=None, h0=None, return_last_state=False, check_finite=True):
    """Sequential reference: x, dt (tracks,T,D); A (D,S); B, C (tracks,T,S); D (D,); h0 (tracks,D,S) -> y (tracks,T,D).

    check_finite=False skips the NaN/inf test of dt, which waits for the GPU (a host sync per call)."""
    _check(x, dt, A, B, C, D, h0, check_finite)
    n, T, d = x.shape
    dtype = x.dtype
    x, dt, A, B, C = x.float(), dt.float(), A.float(), B.float(), C.float()
    h = torch.zeros(n, d, A.shape[1], device=x.device) if h0 is None else h0.float()
    ys = []
    for t in range(T):
        dA = torch.exp(dt[:, t, :, None] * A)
        h = dA * h + (dt[:, t, :, None] * B[:, t, None, :]) * x[:, t, :, None]
        ys.append(torch.einsum("nds,ns->nd", h, C[:, t]))
    y = torch.stack(ys, dim=1)
    if D is not None:
        y = y + D.float() * x
    y = y.to(dtype)
    return (y, h) if return_last_state else y


def _associative_scan(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """h_t = a_t * h_{t-1} + b_t with h_{-1} = 0, along dim 1, in ceil(log2 T) vectorised steps."""
    T = a.shape[1]
    offset = 1
    while offset < T:
        b = torch.cat([b[:, :offset], b[:, offset:] + a[:, offset:] * b[:, :-offset]], dim=1)
        a = torch.cat([a[:, :offset], a[:, offset:] * a[:, :-offset]], dim=1)
        offset *= 2
    return b


def _use_triton(x: torch.Tensor) -> bool:
    if not x.is_cuda and os.environ.get("TRITON_INTERPRET") != "1":
        return False
    # torch.export (the dream env's and block dynamics' AOTInductor packages) traces with fake tensors, which a raw
    # Triton launch cannot take ("Cannot access data pointer", seen on an H100 2026-12-22); there the reference is
    # traced and Inductor generates its own fused kernel. torch.compile's Dynamo traces raw launches, so it keeps ours
    if torch.compiler.is_exporting():
        return False
    try:
        import triton  # noqa: F401
    except ImportError:
        return False
    return True


def selective_scan(x, dt, A, B, C, D=None, h0=None, return_last_state=False, check_finite=True):
    """Same signature and result as `selective_scan_ref`. On CUDA tensors: the Triton kernels
    (`ssm_triton`, forward + backward), whose forward kernel also does the dt check on the values it loads;
    elsewhere a log2(T)-step parallel scan in PyTorch. fp32 state."""
    if _use_triton(x):
        from hclsm.kernels.ssm_triton import selective_scan_triton

        _check(x, dt, A, B, C, D, h0, check_finite=False)  # the shapes here, dt inside the kernel
        return selective_scan_triton(x, dt, A, B, C, D, h0, return_last_state, check_finite)
    _check(x, dt, A, B, C, D, h0, check_finite)
    return selective_scan_torch(x, dt, A, B, C, D, h0, return_last_state)


def selective_scan_torch(x, dt, A, B, C, D=None, h0=None, return_last_state=False):
    """The PyTorch parallel path (CPU default; also a GPU fallback without Triton)."""
    dtype = x.dtype
    xf, dtf = x.float(), dt.float()
    a = torch.exp(dtf[..., None] * A.float())  # (n, T, D, S)
    b = (dtf[..., None] * B.float()[:, :, None, :]) * xf[..., None]
    if h0 is not None:  # fold the initial state into the first input
        b = torch.cat([b[:, :1] + a[:, :1] * h0.float()[:, None], b[:, 1:]], dim=1)
    h = _associative_scan(a, b)
    y = torch.einsum("ntds,nts->ntd", h, C.float())
    if D is not None:
        y = y + D.float() * xf
    y = y.to(dtype)
    return (y, h[:, -1]) if return_last_state else y


def _check_step(h, x, dt, A, B, C, D, check_finite: bool):
    if x.dim() != 2 or dt.shape != x.shape:
        raise ValueError(f"x and dt must both be (tracks, D); got x {tuple(x.shape)}, dt {tuple(dt.shape)}")
    n, d = x.shape
    if A.dim() != 2 or A.shape[0] != d:
        raise ValueError(f"A must be (D, S) with D={d}; got {tuple(A.shape)}")
    s = A.shape[1]
    if h.shape != (n, d, s):
        raise ValueError(f"h must be (tracks, D, S) = {(n, d, s)}; got {tuple(h.shape)}")
    for name, t in (("B", B), ("C", C)):
        if t.shape != (n, s):
            raise ValueError(f"{name} must be (tracks, S) = {(n, s)}; got {tuple(t.shape)}")
    if D is not None and D.shape != (d,):
        raise ValueError(f"D must be (D,) = ({d},); got {tuple(D.shape)}")
    if check_finite and not torch.isfinite(dt).all():
        raise ValueError("dt contains NaN or inf: the step sizes must be finite (softplus of a finite input)")


def selective_state_update_ref(h, x, dt, A, B, C, D=None, check_finite: bool = True):
    """One recurrent step in plain PyTorch: h (tracks,D,S), x, dt (tracks,D), A (D,S), B, C (tracks,S), D (D,)
    -> (y (tracks,D), h_next (tracks,D,S) fp32). Differentiable (training's open-loop rollout uses it).

    check_finite=False skips the NaN/inf check on dt, which on a GPU waits for the device every step;
    callers that validated their inputs once (`HCLSM.imagine`) use it inside their loop.
    """
    _check_step(h, x, dt, A, B, C, D, check_finite)
    dtype = x.dtype
    xf, dtf = x.float(), dt.float()
    # (dt * B) * x == (dt * x) * B: one (tracks, D) product instead of a second (tracks, D, S) one
    h = torch.exp(dtf[..., None] * A.float()) * h.float() + (dtf * xf)[..., None] * B.float()[:, None, :]
    y = torch.einsum("nds,ns->nd", h, C.float())
    if D is not None:
        y = y + D.float() * xf
    return y.to(dtype), h


def selective_state_update(h, x, dt, A, B, C, D=None, check_finite: bool = True):
    """Same signature and result as `selective_state_update_ref`. On CUDA tensors with no gradient to
    track, one fused Triton kernel (`ssm_triton._update`: the state is read and written once instead
    of by five separate elementwise kernels); otherwise the reference."""
    if _use_triton(x) and not (torch.is_grad_enabled() and any(
            t is not None and t.requires_grad for t in (h, x, dt, A, B, C, D))):
        _check_step(h, x, dt, A, B, C, D, check_finite)
        from hclsm.kernels.ssm_triton import selective_state_update_triton

        return selective_state_update_triton(h, x, dt, A, B, C, D)
    return selective_state_update_ref(h, x, dt, A, B, C, D, check_finite)
