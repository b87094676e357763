"""Run by tests/test_kernels.py in a subprocess with TRITON_INTERPRET=1 (set before triton is imported):
checks the Triton kernels against the float64 reference on fresh random inputs, outputs poisoned.

    TRITON_INTERPRET=1 python tests/triton_interpret_check.py    # CPU, Triton's interpreter (the CI test)
    python tests/triton_interpret_check.py --cuda                # the same checks of the compiled kernels on a GPU
    python tests/triton_interpret_check.py --cuda --gluon-only   # only those that run an ssm_gluon kernel
"""

import sys

import torch

from hclsm.kernels import ssm_triton
from hclsm.kernels.ssm_scan import (
    selective_scan,
    selective_scan_ref,
    selective_state_update,
    selective_state_update_ref,
)

ssm_triton.POISON = True
DEV = torch.device("cuda" if "--cuda" in sys.argv else "cpu")
GLUON = (True,) if "--gluon-only" in sys.argv else (False, True)  # the forward kernels the later sections check


def randn(*shape, g):
    """torch.randn from the CPU generator g (the same numbers on either device), on DEV."""
    return torch.randn(*shape, generator=g).to(DEV)


def rand(*shape, g):
    return torch.rand(*shape, generator=g).to(DEV)


SHAPES = [(2, 5, 3, 4), (3, 17, 6, 1), (1, 1, 5, 3), (2, 9, 33, 8)]  # odd D, S = 1, T = 1, D > one block
# for the backward's cached walk, which needs T a multiple of CHUNK (2 and 4): one window of 4, several, a last
# window of 4 in 8
SHAPES_EVEN_T = [(2, 8, 3, 4), (3, 16, 6, 1), (1, 4, 5, 3), (2, 12, 33, 8)]
failures = []
DEFAULTS = dict(ssm_triton.FWD), ssm_triton.CHUNK, dict(ssm_triton.BWD)
# the variants the benchmark compares (the last two: benchmarks/ssm_scan.py --fwd-sweep's exp2 and block_d options,
# block_d 2 so that D = 3..33 spans several blocks with a partial last one, and --bwd-sweep's: atomics or partials,
# exp or exp2, block_d 2 in the backward; CHUNK 2 with odd T, in both dtypes; several tracks a program (2 and 3:
# shapes whose track count they do not divide get fewer). With CHUNK 16 only T = 17 stores a chunk start (the first
# chunk starts from h0 or zero, never stored).
for dtype, tol, prefetch, chunk, launch, bwd in (
        (torch.float32, 1e-5, False, 8, {}, {}), (torch.bfloat16, 1e-2, False, 8, {}, {}),
        (torch.float32, 1e-5, True, 4, {}, {}), (torch.float32, 1e-5, False, 16, {}, {}),
        (torch.float32, 1e-5, True, 4, {"exp2": True, "block_d": 2}, {"partials": False, "exp2": False}),
        (torch.float32, 1e-5, True, 2, {}, {"block_d": 2, "partials": True, "exp2": True}),
        (torch.bfloat16, 1e-2, True, 2, {}, {}), (torch.float32, 1e-5, True, 2, {}, {"partials": False, "block_d": 2}),
        (torch.float32, 1e-5, True, 2, {}, {"tracks": 2, "block_d": 2}),
        (torch.float32, 1e-5, True, 4, {}, {"tracks": 3}),
        (torch.float32, 1e-5, True, 2, {}, {"tracks": 2}),
        # the Gluon forward (ssm_gluon._fwd) as the training forward (FWD["gluon_training"]) under this module's
        # backward, in both dtypes, with several channel blocks (block_d 2), 2 warps with the thread's 16 states in one
        # run, and CHUNK 16 (only T = 17 stores a chunk start)
        (torch.float32, 1e-5, True, 2, {"gluon_training": True}, {}),
        (torch.bfloat16, 1e-2, True, 2, {"gluon_training": True}, {}),
        (torch.float32, 1e-5, True, 4, {"gluon_training": True, "gluon_block_d": 2}, {}),
        (torch.float32, 1e-5, True, 2, {"gluon_training": True, "gluon_warps": 2, "gluon_vec": 16}, {}),
        (torch.float32, 1e-5, True, 16, {"gluon_training": True}, {}),
        # the Gluon backward (ssm_gluon._bwd, BWD["gluon"]) after either forward: both dtypes, CHUNK 4 (a recompute
        # loop of up to 3 steps), several channel blocks and 2 or 3 tracks a program, 2 warps, odd T
        (torch.float32, 1e-5, True, 2, {"gluon_training": True}, {"gluon": True}),
        (torch.bfloat16, 1e-2, True, 2, {}, {"gluon": True}),
        (torch.float32, 1e-5, True, 4, {}, {"gluon": True, "gluon_block_d": 2, "tracks": 2, "gluon_vec": 1}),
        (torch.float32, 1e-5, True, 2, {"gluon_training": True}, {"gluon": True, "tracks": 3, "gluon_warps": 2}),
        # the rows above walk with the inputs staged in shared memory 4 steps at a time, the next window copied
        # during this one (the default, `_walk_track_staged`; bf16 inputs, never staged, walk `_walk_track`): here
        # also without staging (CHUNK 2 and 4), one window at a time, windows of 2 and 16 steps (T = 17: a last window
        # of 1; T = 5 and 9: several windows), several tracks and blocks, and a CHUNK the window does not hold (8 > 4:
        # not staged)
        (torch.float32, 1e-5, True, 2, {}, {"gluon": True, "gluon_stage": 0, "tracks": 2}),
        (torch.float32, 1e-5, True, 4, {}, {"gluon": True, "gluon_stage": 0, "gluon_block_d": 2}),
        (torch.float32, 1e-5, True, 2, {}, {"gluon": True, "gluon_stage_db": 0, "tracks": 3}),
        (torch.float32, 1e-5, True, 4, {}, {"gluon": True, "gluon_stage": 16, "gluon_stage_db": 0, "gluon_block_d": 2}),
        (torch.float32, 1e-5, True, 2, {"gluon_training": True}, {"gluon": True, "gluon_stage": 2, "tracks": 2}),
        (torch.float32, 1e-5, True, 8, {}, {"gluon": True}),
        # the rows above add dA, dD, dB, dC by atomic adds (BWD["gluon_atomics"] 2, the default); here dB, dC alone
        # (1) and none, every gradient as per-program partials (0): staged, with several channel blocks and tracks,
        # and unstaged in bf16
        (torch.float32, 1e-5, True, 2, {}, {"gluon": True, "gluon_atomics": 1, "gluon_block_d": 2, "tracks": 2}),
        (torch.float32, 1e-5, True, 4, {}, {"gluon": True, "gluon_atomics": 0, "gluon_block_d": 2, "tracks": 2}),
        (torch.bfloat16, 1e-2, True, 2, {}, {"gluon": True, "gluon_atomics": 0}),
        # each chunk recomputed once into shared memory by its last step (BWD["gluon_cache"], the chunk it sets
        # where it divides T, the default 4; the rows above: off), on SHAPES_EVEN_T: chunks of 4, 2 and 8, windows
        # of 4 and 8, with and without the second buffer, several tracks and blocks (chunk 8 at T = 4 and 12: the
        # row's CHUNK, uncached)
        (torch.float32, 1e-5, True, 2, {}, {"gluon": True, "gluon_cache": 4, "tracks": 2}),
        (torch.float32, 1e-5, True, 4, {}, {"gluon": True, "gluon_cache": 2, "gluon_block_d": 2}),
        (torch.float32, 1e-5, True, 2, {}, {"gluon": True, "gluon_cache": 2, "gluon_stage_db": 0, "tracks": 3}),
        (torch.float32, 1e-5, True, 2, {}, {"gluon": True, "gluon_cache": 4, "gluon_stage": 8, "gluon_block_d": 2}),
        (torch.float32, 1e-5, True, 8, {}, {"gluon": True, "gluon_cache": 8, "gluon_stage": 8, "tracks": 2})):
    if GLUON == (True,) and not (launch.get("gluon_training") or bwd.get("gluon")):
        continue
    # this module's kernels unless a row names Gluon's (the forward without gradients too: T = 1 launches it)
    ssm_triton.FWD.update({**DEFAULTS[0], "gluon": launch.get("gluon_training", False), "gluon_training": False,
                           "prefetch": prefetch, "exp2": launch.get("exp2", False), **launch})
    ssm_triton.BWD.update({**DEFAULTS[2], "gluon": False, "gluon_cache": 0, **bwd})
    ssm_triton.CHUNK = chunk
    for k, (n, T, D, S) in enumerate(SHAPES_EVEN_T if bwd.get("gluon_cache") else SHAPES):
        g = torch.Generator().manual_seed(100 + k)
        x = randn(n, T, D, g=g)
        dt = torch.nn.functional.softplus(randn(n, T, D, g=g))
        A = -rand(D, S, g=g) * 2 - 0.1
        B, C = randn(n, T, S, g=g), randn(n, T, S, g=g)
        Dv, h0 = randn(D, g=g), randn(n, D, S, g=g)
        args = [t.to(dtype).requires_grad_(True) for t in (x, dt, A, B, C, Dv, h0)]
        ref_args = [t.detach().double().requires_grad_(True) for t in args]
        y, h = selective_scan(*args, return_last_state=True)  # dispatches to Triton under the interpreter
        yr, hr = selective_scan_ref(*ref_args, return_last_state=True)
        gy, gh = randn(y.shape, g=g), randn(h.shape, g=g)
        torch.autograd.backward([y, h], [gy.to(y.dtype), gh])
        torch.autograd.backward([yr, hr], [gy.to(y.dtype).double(), gh.double()])

        def rel(a, b):
            return ((a.double() - b).abs().max() / (b.abs().max() + 1e-12)).item()

        checks = {"y": rel(y, yr), "h": rel(h, hr)}
        checks |= {f"d{name}": rel(a.grad, b.grad) for name, a, b in zip("x dt A B C D h0".split(), args, ref_args,
                                                                        strict=True)}
        for name, err in checks.items():
            if not err < tol:  # NaN (an unwritten, poisoned element) fails too
                used = ssm_triton.training_chunk(T, dtype == torch.float32)  # the row's CHUNK or the cached walk's
                failures.append(f"{dtype} prefetch={prefetch} chunk={used} fwd {launch} bwd {bwd} {(n, T, D, S)} "
                                f"{name}: rel err {err}")
ssm_triton.FWD.update(DEFAULTS[0])  # back to the defaults for the checks below
ssm_triton.CHUNK = DEFAULTS[1]
ssm_triton.BWD.update(DEFAULTS[2])
# the forward without gradients (no chunk-start states stored), with and without the dt check, in both forwards
for k, ((n, T, D, S), gluon) in enumerate((shape, gluon) for gluon in GLUON for shape in SHAPES):
    ssm_triton.FWD.update(gluon=gluon)
    g = torch.Generator().manual_seed(200 + k)
    x, dt = randn(n, T, D, g=g), torch.nn.functional.softplus(randn(n, T, D, g=g))
    A = -rand(D, S, g=g) - 0.1
    B, C, Dv, h0 = (randn(n, T, S, g=g), randn(n, T, S, g=g), randn(D, g=g),
                    randn(n, D, S, g=g))
    yr, hr = selective_scan_ref(*(t.double() for t in (x, dt, A, B, C, Dv, h0)), return_last_state=True)
    for check in (True, False):
        with torch.no_grad():
            y, h = selective_scan(x, dt, A, B, C, Dv, h0, return_last_state=True, check_finite=check)
        for name, a, b in (("y", y, yr), ("h", h, hr)):
            err = ((a.double() - b).abs().max() / b.abs().max()).item()
            if not err < 1e-5:
                failures.append(f"no-grad forward gluon={gluon} check_finite={check} {(n, T, D, S)} {name}: "
                                f"rel err {err}")
    with torch.no_grad():  # y alone: the last state is neither written nor returned (STORE_LAST off)
        y = selective_scan(x, dt, A, B, C, Dv, h0, check_finite=False)
    err = ((y.double() - yr).abs().max() / yr.abs().max()).item()
    if not (isinstance(y, torch.Tensor) and err < 1e-5):
        failures.append(f"no-grad forward gluon={gluon} without the last state {(n, T, D, S)} y: rel err {err}")
ssm_triton.FWD.update(DEFAULTS[0])
# the dt check inside the forward kernel (CHECK): one NaN or inf anywhere in dt, in the last channel block
# (block_d 2, D = 5) or at the last step, raises in both forwards (with and without gradients) of both kernels;
# check_finite=False lets it through
BAD_DT = (((0, 0, 0), float("nan")), ((1, 5, 4), float("inf")), ((1, 2, 3), -float("inf")))
for gluon, (where, value) in ((gluon, w) for gluon in GLUON for w in BAD_DT):
    ssm_triton.FWD.update(block_d=2, gluon_block_d=2, gluon=gluon, gluon_training=gluon)
    g = torch.Generator().manual_seed(400)
    x, dt = randn(2, 6, 5, g=g), torch.nn.functional.softplus(randn(2, 6, 5, g=g))
    A = -rand(5, 3, g=g) - 0.1
    B, C = randn(2, 6, 3, g=g), randn(2, 6, 3, g=g)
    dt[where] = value
    for grad in (False, True):
        xs = [t.clone().requires_grad_(grad) for t in (x, dt, A, B, C)]
        try:
            selective_scan(*xs)
            failures.append(f"gluon={gluon} dt[{where}] = {value}, grad={grad}: no error")
        except ValueError as e:
            if "NaN or inf" not in str(e):
                failures.append(f"gluon={gluon} dt[{where}] = {value}, grad={grad}: wrong message {e}")
        try:  # the flag the failed call raised is zero again: a finite dt passes the check
            clean = xs[1].detach().nan_to_num(1.0, 1.0, 1.0)
            selective_scan(xs[0], clean, *xs[2:])
        except ValueError as e:
            failures.append(f"gluon={gluon} a finite dt after dt[{where}] = {value}, grad={grad}: {e}")
        with torch.no_grad():
            y = selective_scan(*xs, check_finite=False)
        if torch.isfinite(y).all():
            failures.append(f"gluon={gluon} dt[{where}] = {value}: check_finite=False output is finite")
ssm_triton.FWD.update(DEFAULTS[0])
# without D and h0 (the HAS_D / HAS_H0 = False paths: the first chunk starts from zero), gradients of the remaining
# inputs, with each kernel set's forward and backward
for gluon in GLUON:
    ssm_triton.BWD.update({**DEFAULTS[2], "gluon": gluon})
    ssm_triton.FWD.update(gluon=gluon, gluon_training=gluon)
    g = torch.Generator().manual_seed(7)
    x, dt = randn(2, 6, 5, g=g), torch.nn.functional.softplus(randn(2, 6, 5, g=g))
    A = -rand(5, 3, g=g) - 0.1
    B, C = randn(2, 6, 3, g=g), randn(2, 6, 3, g=g)
    args = [t.requires_grad_(True) for t in (x, dt, A, B, C)]
    ref_args = [t.detach().double().requires_grad_(True) for t in args]
    selective_scan(*args).square().sum().backward()
    selective_scan_ref(*ref_args).square().sum().backward()
    for name, a, b in zip("x dt A B C".split(), args, ref_args, strict=True):
        err = ((a.grad.double() - b.grad).abs().max() / b.grad.abs().max()).item()
        if not err < 1e-5:
            failures.append(f"no D/h0, gluon={gluon}: d{name} rel err {err}")
ssm_triton.BWD.update(DEFAULTS[2])
ssm_triton.FWD.update(DEFAULTS[0])
# the fused one-step update (no autograd: it is only dispatched to when no input needs a gradient)
for dtype, tol in ((torch.float32, 1e-5), (torch.bfloat16, 1e-2)):
    for k, (n, D, S) in enumerate([(3, 6, 4), (2, 33, 1), (1, 5, 16)]):
        g = torch.Generator().manual_seed(300 + k)
        h = randn(n, D, S, g=g)
        x, dt = randn(n, D, g=g).to(dtype), torch.nn.functional.softplus(randn(n, D, g=g))
        A = -rand(D, S, g=g) - 0.1
        B, C, Dv = randn(n, S, g=g), randn(n, S, g=g), randn(D, g=g)
        for d in (Dv, None):
            h_before = h.clone()
            y, hn = selective_state_update(h, x, dt, A, B, C, d)  # Triton under the interpreter
            yr, hr = selective_state_update_ref(h.double(), x.double(), dt.double(), A.double(), B.double(),
                                                C.double(), None if d is None else d.double())
            for name, a, b in (("y", y, yr), ("h_next", hn, hr)):
                err = ((a.double() - b).abs().max() / b.abs().max()).item()
                if not err < tol:
                    failures.append(f"state update {dtype} {(n, D, S)} D={d is not None} {name}: rel err {err}")
            if not torch.equal(h, h_before):
                failures.append("state update wrote into its input state")
# torch.export (the AOTInductor packages of the dream env) traces with fake tensors, which a Triton launch cannot take:
# exporting the one-step update and the scan must trace the reference instead (an H100 run failed here, 2026-12-22)


class _Step(torch.nn.Module):
    def forward(self, h, x, dt, A, B, C, Dv, xs, dts, Bs, Cs):
        y, hn = selective_state_update(h, x, dt, A, B, C, Dv, check_finite=False)
        return y, hn, selective_scan(xs, dts, A, Bs, Cs, Dv, h, check_finite=False)


g = torch.Generator().manual_seed(500)
n, T, D, S = 2, 4, 5, 3
step_args = (randn(n, D, S, g=g), randn(n, D, g=g), rand(n, D, g=g),
             -rand(D, S, g=g) - 0.1, randn(n, S, g=g), randn(n, S, g=g),
             randn(D, g=g), randn(n, T, D, g=g), rand(n, T, D, g=g),
             randn(n, T, S, g=g), randn(n, T, S, g=g))
with torch.no_grad():
    try:
        exported = torch.export.export(_Step(), step_args).module()(*step_args)
        h, x, dt, A, B, C, Dv, xs, dts, Bs, Cs = step_args
        expected = (*selective_state_update_ref(h, x, dt, A, B, C, Dv), selective_scan_ref(xs, dts, A, Bs, Cs, Dv, h))
        for name, a, b in zip(("y", "h_next", "scan y"), exported, expected, strict=True):
            if not torch.allclose(a, b, atol=1e-5):
                failures.append(f"exported {name} differs from the reference by {(a - b).abs().max().item()}")
    except RuntimeError as e:
        failures.append(f"torch.export of the update and scan failed: {str(e).splitlines()[0]}")
print("\n".join(failures) or "ok")
sys.exit(1 if failures else 0)
