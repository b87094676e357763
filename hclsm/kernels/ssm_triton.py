"""Triton selective scan: forward and backward kernels, same math and signature as `ssm_scan.selective_scan_ref`.

Forward: one program per (track, BLOCK_D channels) holds h (BLOCK_D, S) in fp32 registers and walks
T; it stores y, the last state, and the state at the start of every CHUNK steps but the first (T / CHUNK - 1
states, never one per step; the first is h0 or zero; every 4 steps where the Gluon backward walks cached:
`training_chunk`). Backward: the same programs walk the chunks in reverse;
inside a chunk the states h_{t-1} are recomputed from the chunk's stored start (O(T * CHUNK) work, no per-step
states in HBM). Gradients that sum over channels (dB, dC) or over tracks (dA, dD) are either written
as per-program partials that PyTorch sums afterwards (BWD["partials"], the default: no two programs
write one address) or combined with atomic adds into fp32 buffers.

`_update` is one recurrent step (imagination and planning call it once per imagined step).

By default the forward without gradients and the backward are `ssm_gluon`'s (FWD["gluon"], BWD["gluon"]): the same
math and arguments with the register layout written out (Triton moves this module's per-step vectors through shared
memory, with barriers); the training forward is this module's `_fwd` (FWD["gluon_training"]).

Tested against the reference on CPU through Triton's interpreter (TRITON_INTERPRET=1).
"""

from __future__ import annotations

import functools
import threading

import torch
import triton
import triton.language as tl

from hclsm.kernels.ssm_scan import DT_NOT_FINITE

# Forward launch options, and CHUNK (steps between stored states: the backward recomputes up to CHUNK - 1
# steps per step, the forward stores T / CHUNK states); benchmarks/ssm_scan.py times the variants side by side.
# block_d None: _blocks' choice (4096 // S channels per program); exp2: tl.exp2 on A * log2(e), scaled once per
# program, where tl.exp multiplies by log2(e) on every element (benchmarks/ssm_scan.py --fwd-sweep times both).
# exp2 with 2 warps since 2026-12-15: the one H100 sweep so far (run beside data generation, so noisy;
# benchmarks/results/h100/ssm_scan_fwd_sweep_contended.md) had exp2 faster for all 12 (block_d, warps) pairs
# at (512,16,512,64), 0.150 ms at 2 warps vs 0.243 for the former {"num_warps": 4, "exp2": False}, same error.
# gluon: the forward without gradients (no chunk starts stored: inference, imagination) is ssm_gluon._fwd, the same
# math with its register layout written out (no layout conversions or barriers in its loop), always prefetching and
# using exp2, at gluon_block_d channels (None: 1024 // S) and gluon_warps warps, each thread holding runs of gluon_vec
# consecutive states (None: all of its BLOCK_S / TS in one run); gluon_training: the training forward too. On an H200
# (2026-12-24, session 39, benchmarks/NOTES.md) the Gluon forward without gradients took 0.111-0.118 ms at
# (512,16,512,64) against 0.134-0.157 (--fwd-sweep, two runs), and was faster at the other large shapes (H100, the
# same day: 0.114 against 0.135), but the training forward took 0.243-0.318 ms against 0.182 (--profile), so training
# keeps this module's _fwd. Tried in session 40 (H200, benchmarks/NOTES.md) and not kept: the Gluon training forward
# storing its chunk starts at the constant stride BLOCK_S, unmasked (128 registers built for sm_90, not 182), with 4 or
# 8 threads a channel row and runs of 4 to 16 states: 0.190-0.243 ms against this module's 0.183.
FWD = {"gluon": True, "gluon_training": False, "gluon_block_d": None, "gluon_warps": 1, "gluon_vec": 4,
       "prefetch": True, "num_warps": 2, "block_d": None, "exp2": True}
# CHUNK 2 since 2026-12-17: fastest forward + backward at 3 of the 4 benchmark shapes in the one sweep so far (H200,
# benchmarks/results/h200/2026-12-17_session14/ssm_scan_bwd_sweep.md), 1.34 ms against 1.45 with CHUNK 4 at
# (512,16,512,64); it stores T / 2 states for the backward (537 MB there, fp32), CHUNK 4 half that. Since session 37
# the first chunk's start (h0 or zero) is not stored (`_chunk_start` reads it): T / 2 - 1 states, 470 MB there;
# on an H200 (2026-12-24, benchmarks/ssm_scan.py --profile, the two versions taking turns, twice) forward +
# backward as one CUDA graph took 0.809 / 0.809 ms against 0.824 / 0.823 (the forward 0.183 against 0.192 ms).
# Since session 44 the default Gluon backward walks chunks of 4 cached where it can (BWD["gluon_cache"] below,
# `training_chunk`); CHUNK is the chunk everywhere else.
CHUNK = 2
# Backward launch options. block_d None: _blocks' choice, capped at 2048 // S channels: the backward holds about
# seven (BLOCK_D, S) fp32 tiles (state, adjoint, recomputed state, decay, A, dA, products) where the forward holds
# three, so at the forward's 4096 // S they no longer fit in registers. partials: dA, dD, dB, dC as per-program
# partial sums (summed by PyTorch after the launch) instead of atomic adds: at (512,16,512,64) every element of dA
# is otherwise added to by all 512 tracks. benchmarks/ssm_scan.py --bwd-sweep times the options; in its H200 run
# (2026-12-17) block_d 32 (this choice at S = 64), 2 warps and partials were fastest at 3 of 4 shapes.
# Tried and removed (benchmarks/NOTES.md): the paired walk (session 27: with CHUNK 2, each chunk's first state kept in
# registers for both of its steps; commit 4fc5ef0 has it), slower in every H200 run (session 37, as one CUDA graph:
# 1.000 ms against 0.809, 0.912-0.921 at block_d 16); session 36's scan backward (each chunk of 4 steps as two
# associative scans over (D, T, S) register tiles, one state stored per chunk; commit b8c27ae has it): 1.08-1.10 ms as
# one CUDA graph on an H200 (2026-12-24) against the default's 0.81-0.87 in the same runs, though it stored 3 states
# where the default stored 8. Session 32's time-parallel kernels (all T at once) had been 3x slower.
# tracks (4 since 2026-12-24): tracks a program walks one after another (`bwd_tracks`: fewer where the launch would
# leave under 8 programs per multiprocessor), summing their dA, dD in registers, so the partials PyTorch sums after the
# launch are a quarter as large (67 -> 17 MB at (512,16,512,64)). On an H200 (benchmarks/ssm_scan.py --profile, two
# runs, 2026-12-24) forward + backward took 0.816 / 0.825 ms of GPU time as one CUDA graph against 0.872 / 0.884 with
# one track a program (the partial sums 39 against 70 us, the backward 564 against 592); 8 tracks: 0.809.
# Tried in session 37 and removed (benchmarks/NOTES.md): the paired walk with each chunk's loads issued during the
# later chunk's math (prefetch), at block_d 16: 0.850 / 0.856 ms with one track a program, against paired_bd16's
# 0.912 / 0.921, but 0.866 at 4 tracks (8 B spilled), behind the default; dB and dC as atomic adds (only a track's
# channel blocks share them): 1.079 ms at 4 tracks, against 0.825 with partials.
# gluon: the backward is ssm_gluon._bwd (the step-by-step walk with partials and exp2, its layout written out: at 1
# warp its sums over channels are shuffles, no barrier), at gluon_block_d channels (None: 1024 // S) and gluon_warps
# warps, TS gluon_ts threads a channel row, runs of gluon_vec states a thread (None: all of its states in one run).
# Default since session 39: on an H200 (2026-12-24, benchmarks/ssm_scan.py --profile, two runs) the backward took
# 0.409 ms against this module's 0.553-0.556, forward + backward 0.671 ms as one CUDA graph against 0.800 (the
# partial sums of its twice as many channel blocks 0.055 ms against 0.038); runs of 4 states: 0.459 ms. On an H100
# (the same day, benchmarks/ssm_scan.py --no-compile) forward + backward as one CUDA graph took 0.743 ms against 0.860.
# Tried in session 40 on an H200 and removed (benchmarks/NOTES.md; as one CUDA graph at (512,16,512,64), against the
# default's 0.671 ms in the same runs): every load of a step issued before any is used, the chunk start and the
# recompute's inputs included (0.681); the dB, dC partials laid out by channel block, (NBLK, tracks, T, S) (0.672; the
# sums take 0.054 ms either way); the chunk starts read at the constant stride BLOCK_S, unmasked (227 registers built
# for sm_90, not 254, but 0.722).
# Since session 41 both backwards' step (`_grad_step`) never forms h_t (one tile fewer live: the Gluon backward's loop
# 841 instructions a step built for sm_90, not 876): on an H200 (benchmarks/ssm_scan.py --profile, two runs) the
# Gluon backward took 0.384-0.386 ms against 0.408, forward + backward 0.646 ms as one CUDA graph against 0.671, and
# it was faster at all four shapes; this module's backward (the fallback without Gluon) took 0.830 ms with it in a
# later run, against 0.800-0.808 with h_t in sessions 39-40 (other machines). Tried then and removed: see
# benchmarks/ssm_scan.py's BWD_VARIANTS.
# gluon_stage (session 42): the Gluon backward reads its step's x, dt, dy, B, C from shared memory, copied there
# asynchronously gluon_stage steps at a time (0: from global memory at each step, `_walk_track`), and with
# gluon_stage_db the next window is copied while this one is walked (`ssm_gluon._walk_track_staged`; fp32 inputs
# only, see bwd_launch). On an H100 (2026-12-24, benchmarks/ssm_scan.py --profile, two runs) forward + backward as one
# CUDA graph took 0.696-0.697 ms at 4 steps with the second buffer, against 0.722-0.724 unstaged (the backward 0.379
# against 0.406 ms), and it was faster at all four shapes (--no-compile); 4 without it 0.716-0.719, 8 0.719-0.720,
# 8 with it 0.756-0.759, 16 1.62 (its unrolled window spills).
# gluon_atomics (session 43): the Gluon backward adds dB, dC (1), and dA, dD too (2), into their final buffers by
# relaxed atomic adds (REDG, no fence) rather than writing per-program partials that PyTorch sums after the launch
# (0; at (512,16,512,64) the dB, dC partials are 134 MB). On an H100 (2026-12-24, benchmarks/ssm_scan.py --profile,
# two runs) forward + backward as one CUDA graph took 0.634 / 0.636 ms with 2, 0.645 / 0.647 with 1, against 0.698 /
# 0.699 with partials (H200: 0.591, 0.600, 0.626), and 2 was faster at all four shapes (--no-compile). The order of
# the adds varies from run to run (the gradients' last bits too), so deterministic mode writes partials
# (`bwd_launch`). Tried then and removed: the window's chunk starts copied into shared memory with its inputs (H100:
# 0.659 ms against 0.636, 40 B spilled; benchmarks/results/default_2026-12-24/session43/stage_h_as_timed.diff).
# tracks 8 since session 43 (4 before): with the adds atomic, a program's tracks no longer size any partials; H100,
# same day, two runs: 0.631 / 0.631 ms against 0.636 / 0.636, and as fast or faster at all four shapes; 1 track 0.764.
# gluon_cache (session 43; 4, the default, since session 44): the chunk length c of the cached walk, or 0 (off). Where
# the staged Gluon backward runs (fp32 inputs, T > 1) and c divides T and gluon_stage, the training forward stores a
# chunk start every c steps, not CHUNK (`training_chunk`), and the backward recomputes each chunk once, at its last
# step, into shared memory, the chunk's other steps reading h_{t-1} back ((c - 1) / c advances a step: 0.75 at c = 4,
# where the uncached walk at CHUNK 4 makes 1.5). On an H100 (2026-12-24, benchmarks/ssm_scan.py --profile, two runs)
# forward + backward as one CUDA graph took 0.578 / 0.578 ms at c = 4 against the uncached default's 0.631 / 0.631
# (the training forward 0.155 ms against 0.216: 201 MB of chunk starts, not 470; the backward 0.389 against 0.378),
# 0.651 / 0.652 at c = 2, and c = 4 was faster at all four shapes (--no-compile: 0.066 / 0.574 / 2.221 / 4.413 ms
# against 0.071 / 0.629 / 2.487 / 5.164). Elsewhere (T not a multiple of c, bf16 inputs, ssm_triton's backward) the
# chunk stays CHUNK, uncached.
BWD = {"gluon": True, "gluon_block_d": None, "gluon_warps": 1, "gluon_ts": 8, "gluon_vec": None, "gluon_stage": 4,
       "gluon_stage_db": 1, "gluon_atomics": 2, "gluon_cache": 4, "block_d": None, "num_warps": 2, "partials": True,
       "exp2": True, "tracks": 8}
POISON = False  # tests set this: outputs start as NaN, so any element a kernel fails to write shows up


def _out(*shape, device):
    return torch.full(shape, float("nan"), device=device) if POISON else torch.empty(*shape, device=device)


@triton.jit
def _tile(A_ptr, D_ptr, Dm, S, HAS_D: tl.constexpr, BLOCK_D: tl.constexpr, BLOCK_S: tl.constexpr):
    """This program's track n and channel block: offsets, masks, A (BLOCK_D, BLOCK_S) and D (BLOCK_D,) in
    fp32, and hoff, the offsets of its (BLOCK_D, BLOCK_S) tile in a (tracks, D, S) state."""
    n = tl.program_id(0)
    offs_d = tl.program_id(1) * BLOCK_D + tl.arange(0, BLOCK_D)
    offs_s = tl.arange(0, BLOCK_S)
    md = offs_d < Dm
    ms = offs_s < S
    m2 = md[:, None] & ms[None, :]
    A = tl.load(A_ptr + offs_d[:, None] * S + offs_s[None, :], mask=m2, other=0.0).to(tl.float32)
    if HAS_D:
        Dv = tl.load(D_ptr + offs_d, mask=md, other=0.0).to(tl.float32)
    else:
        Dv = tl.zeros((BLOCK_D,), dtype=tl.float32)
    hoff = n * Dm * S + offs_d[:, None] * S + offs_s[None, :]
    return n, offs_d, offs_s, md, ms, m2, A, Dv, hoff


@triton.jit
def _state_or_zero(ptr, hoff, m2, PRESENT: tl.constexpr, BLOCK_D: tl.constexpr, BLOCK_S: tl.constexpr):
    """(BLOCK_D, BLOCK_S) fp32 state tile at ptr + hoff, or zeros where the caller passed none."""
    if PRESENT:
        return tl.load(ptr + hoff, mask=m2, other=0.0).to(tl.float32)
    return tl.zeros((BLOCK_D, BLOCK_S), dtype=tl.float32)


@triton.jit
def _inputs_at(x_ptr, dt_ptr, B_ptr, row, Dm, S, offs_d, md, offs_s, ms):
    """x_t, dt_t (BLOCK_D,) and B_t (BLOCK_S,) of one (track, time) row, in fp32."""
    x = tl.load(x_ptr + row * Dm + offs_d, mask=md, other=0.0).to(tl.float32)
    dt = tl.load(dt_ptr + row * Dm + offs_d, mask=md, other=0.0).to(tl.float32)
    Bt = tl.load(B_ptr + row * S + offs_s, mask=ms, other=0.0).to(tl.float32)
    return x, dt, Bt


@triton.jit
def _decay(A, dt, EXP2: tl.constexpr):
    """exp(dt_t A) on a (BLOCK_D, BLOCK_S) tile; EXP2: A arrives already scaled by log2(e)."""
    if EXP2:
        return tl.exp2(dt[:, None] * A)
    return tl.exp(dt[:, None] * A)


@triton.jit
def _advance(h, A, x, dt, Bt, EXP2: tl.constexpr):
    """h_t = exp(dt_t A) h_{t-1} + (dt_t x_t) B_t on a (BLOCK_D, BLOCK_S) tile; EXP2: A arrives scaled by log2(e)."""
    return _decay(A, dt, EXP2) * h + (dt * x)[:, None] * Bt[None, :]


@triton.jit
def _readout(h, Ct, Dv, x, HAS_D: tl.constexpr):
    """y_t = h_t C_t (+ D x_t): (BLOCK_D,)."""
    y = tl.sum(h * Ct[None, :], axis=1)
    if HAS_D:
        y += Dv * x
    return y


@triton.jit
def _fwd_step(h, nbad, A, x, dt, Bt, Ct, Dv, y_ptr, row, Dm, offs_d, md, HAS_D: tl.constexpr, EXP2: tl.constexpr,
              CHECK: tl.constexpr):
    """One forward step on the loaded inputs: (h_t, the dt check's flags), y_t written. CHECK: nbad (BLOCK_D,) is
    raised to 1 where dt_t is NaN or +-inf (both fail |dt| <= FLT_MAX; masked channels load 0)."""
    if CHECK:
        nbad = tl.maximum(nbad, tl.where(tl.abs(dt) <= 3.4028234663852886e38, 0.0, 1.0))
    h = _advance(h, A, x, dt, Bt, EXP2)
    tl.store(y_ptr + row * Dm + offs_d, _readout(h, Ct, Dv, x, HAS_D), mask=md)
    return h, nbad


@triton.jit
def _fwd(x_ptr, dt_ptr, A_ptr, B_ptr, C_ptr, D_ptr, h0_ptr, y_ptr, hlast_ptr, hck_ptr, bad_ptr,
         T, Dm, S, NCK,
         HAS_D: tl.constexpr, HAS_H0: tl.constexpr, CHUNK: tl.constexpr, PREFETCH: tl.constexpr,
         SAVE: tl.constexpr, STORE_LAST: tl.constexpr, EXP2: tl.constexpr, CHECK: tl.constexpr,
         BLOCK_D: tl.constexpr, BLOCK_S: tl.constexpr):
    """STORE_LAST: write the last state; without it (no caller reads it) the forward writes y alone, which at
    (512,16,512,64) is 17 MB against the state's 67 MB. CHECK: raise bad_ptr[0] (zeroed by the caller) to 1 if
    any dt this program reads is NaN or +-inf: the dt check on values already in registers, where a separate
    torch.isfinite(dt).all() reads dt again and must finish before this kernel is launched."""
    n, offs_d, offs_s, md, ms, m2, A, Dv, hoff = _tile(A_ptr, D_ptr, Dm, S, HAS_D, BLOCK_D, BLOCK_S)
    if EXP2:
        A = A * 1.4426950408889634  # log2(e): exp(dt A) = exp2(dt (A log2 e))
    h = _state_or_zero(h0_ptr, hoff, m2, HAS_H0, BLOCK_D, BLOCK_S)
    x, dt, Bt = _inputs_at(x_ptr, dt_ptr, B_ptr, n * T, Dm, S, offs_d, md, offs_s, ms)
    Ct = tl.load(C_ptr + n * T * S + offs_s, mask=ms, other=0.0).to(tl.float32)
    nbad = tl.zeros([BLOCK_D], dtype=tl.float32)
    for t in range(0, T):
        if SAVE and t % CHUNK == 0 and t >= CHUNK:  # the backward's chunk starts but the first (h0 or zero: not
            # stored); a forward without gradients skips them
            tl.store(hck_ptr + (n * NCK + t // CHUNK - 1) * Dm * S + offs_d[:, None] * S + offs_s[None, :], h, mask=m2)
        row = n * T + t
        if PREFETCH:  # issue step t+1's loads before step t's math: they do not depend on h
            nxt = n * T + tl.minimum(t + 1, T - 1)
            xn, dtn, Bn = _inputs_at(x_ptr, dt_ptr, B_ptr, nxt, Dm, S, offs_d, md, offs_s, ms)
            Cn = tl.load(C_ptr + nxt * S + offs_s, mask=ms, other=0.0).to(tl.float32)
        else:
            x, dt, Bt = _inputs_at(x_ptr, dt_ptr, B_ptr, row, Dm, S, offs_d, md, offs_s, ms)
            Ct = tl.load(C_ptr + row * S + offs_s, mask=ms, other=0.0).to(tl.float32)
        h, nbad = _fwd_step(h, nbad, A, x, dt, Bt, Ct, Dv, y_ptr, row, Dm, offs_d, md, HAS_D, EXP2, CHECK)
        if PREFETCH:
            x, dt, Bt, Ct = xn, dtn, Bn, Cn
    if STORE_LAST:
        tl.store(hlast_ptr + hoff, h, mask=m2)
    if CHECK:
        tl.atomic_max(bad_ptr, tl.max(nbad, axis=0))


@triton.jit
def _readout_inputs_at(C_ptr, dy_ptr, row, Dm, S, offs_d, md, offs_s, ms):
    """C_t (BLOCK_S,) and dL/dy_t (BLOCK_D,) of one (track, time) row, in fp32: what the backward's step t reads
    beside _inputs_at's, loaded by the walk before the step's math (as measured on the H200, 2026-12-24)."""
    Ct = tl.load(C_ptr + row * S + offs_s, mask=ms, other=0.0).to(tl.float32)
    dy = tl.load(dy_ptr + row * Dm + offs_d, mask=md, other=0.0).to(tl.float32)
    return Ct, dy


@triton.jit
def _grad_step(g, dA_acc, dD_acc, q, dAt, x, dt, Bt, Ct, dy, row, A, Dv, dx_ptr, ddt_ptr, dB_ptr, dC_ptr,
               Dm, S, offs_d, md, offs_s, ms, blk, nblk, HAS_D: tl.constexpr, PARTIALS: tl.constexpr,
               EXP2: tl.constexpr):
    """One step t of the backward, given q = exp(dt_t A) h_{t-1} and exp(dt_t A) (dAt) as (BLOCK_D, BLOCK_S) tiles,
    the step's inputs (x, dt, Bt, Ct, dy) and dL/dh_t from the steps after t (g): writes dx_t, ddt_t and this
    program's dB_t, dC_t (partials or atomic adds), adds to the dA and dD accumulators, and returns
    (dL/dh_{t-1}, dA_acc, dD_acc). h_t = q + (dt_t x_t) B_t is never formed: dC_t = sum over channels of h_t dy_t is
    sum q dy_t + B_t sum dt_t x_t dy_t, and dL/d(dt_t A) is g q, so one tile fewer is live through the step (on an H200,
    2026-12-24: the Gluon backward 0.384 ms against 0.408 with h_t, benchmarks/NOTES.md, session 41)."""
    g += dy[:, None] * Ct[None, :]  # dL/dh_t
    dtx = dt * x
    dCt = tl.sum(q * dy[:, None], axis=0) + Bt * tl.sum(dtx * dy, axis=0)
    gB = tl.sum(g * Bt[None, :], axis=1)
    dx = dt * gB
    if HAS_D:
        dx += Dv * dy
        dD_acc += dy * x
    tl.store(dx_ptr + row * Dm + offs_d, dx, mask=md)
    gdA = g * q
    ddt = tl.sum(gdA * A, axis=1)
    if EXP2:
        ddt = ddt * 0.6931471805599453  # A here is A log2(e)
    tl.store(ddt_ptr + row * Dm + offs_d, ddt + x * gB, mask=md)
    dA_acc += gdA * dt[:, None]
    dBt = tl.sum(g * dtx[:, None], axis=0)
    if PARTIALS:
        tl.store(dC_ptr + (row * nblk + blk) * S + offs_s, dCt, mask=ms)
        tl.store(dB_ptr + (row * nblk + blk) * S + offs_s, dBt, mask=ms)
    else:
        # relaxed: the adds need no order among themselves, only to be done when the kernel is (Triton's default,
        # acq_rel, fences every add)
        tl.atomic_add(dC_ptr + row * S + offs_s, dCt, mask=ms, sem="relaxed")
        tl.atomic_add(dB_ptr + row * S + offs_s, dBt, mask=ms, sem="relaxed")
    return g * dAt, dA_acc, dD_acc  # dL/dh_{t-1}


@triton.jit
def _chunk_start(hck_ptr, h0_ptr, n, c, NCK, Dm, S, offs_d, offs_s, m2, HAS_H0: tl.constexpr):
    """The state at the start of chunk c of track n, (BLOCK_D, BLOCK_S) fp32. The training forward stores every
    chunk's start but the first, which is h0, or zero without one: one state a track less to write
    and read."""
    tile = offs_d[:, None] * S + offs_s[None, :]
    hs = tl.load(hck_ptr + (n * NCK + c - 1) * Dm * S + tile, mask=m2 & (c > 0), other=0.0)
    if HAS_H0:
        hs += tl.load(h0_ptr + n * Dm * S + tile, mask=m2 & (c == 0), other=0.0).to(tl.float32)
    return hs


@triton.jit
def _walk_track(g, dA_acc, dD_acc, n, x_ptr, dt_ptr, B_ptr, C_ptr, dy_ptr, hck_ptr, h0_ptr, dx_ptr, ddt_ptr, dB_ptr,
                dC_ptr, A, Dv, T, Dm, S, NCK, offs_d, md, offs_s, ms, m2, blk, nblk, HAS_D: tl.constexpr,
                HAS_H0: tl.constexpr, CHUNK: tl.constexpr, PARTIALS: tl.constexpr, EXP2: tl.constexpr):
    """The step-by-step backward walk of track n, t = T-1 .. 0 (`_grad_step` at each step, h_{t-1} recomputed from
    its chunk's start: the stored state, or h0 or zero for the first chunk) -> (dL/dh0 of the track, dA_acc, dD_acc).
    Both backwards call it (this module's, ssm_gluon's)."""
    for i in range(0, T):
        t = T - 1 - i
        c0 = (t // CHUNK) * CHUNK
        hp = _chunk_start(hck_ptr, h0_ptr, n, t // CHUNK, NCK, Dm, S, offs_d, offs_s, m2, HAS_H0)
        for u in range(c0, t):
            xu, dtu, Bu = _inputs_at(x_ptr, dt_ptr, B_ptr, n * T + u, Dm, S, offs_d, md, offs_s, ms)
            hp = _advance(hp, A, xu, dtu, Bu, EXP2)
        row = n * T + t
        x, dt, Bt = _inputs_at(x_ptr, dt_ptr, B_ptr, row, Dm, S, offs_d, md, offs_s, ms)
        Ct, dy = _readout_inputs_at(C_ptr, dy_ptr, row, Dm, S, offs_d, md, offs_s, ms)
        dAt = _decay(A, dt, EXP2)
        g, dA_acc, dD_acc = _grad_step(g, dA_acc, dD_acc, dAt * hp, dAt, x, dt, Bt, Ct, dy, row, A, Dv, dx_ptr,
                                       ddt_ptr, dB_ptr, dC_ptr, Dm, S, offs_d, md, offs_s, ms, blk, nblk, HAS_D,
                                       PARTIALS, EXP2)
    return g, dA_acc, dD_acc


@triton.jit
def _bwd(x_ptr, dt_ptr, A_ptr, B_ptr, C_ptr, D_ptr, h0_ptr, hck_ptr, dy_ptr, dhlast_ptr,
         dx_ptr, ddt_ptr, dA_ptr, dB_ptr, dC_ptr, dD_ptr, dh0_ptr,
         T, Dm, S, NCK,
         HAS_D: tl.constexpr, HAS_DHLAST: tl.constexpr, HAS_H0: tl.constexpr, CHUNK: tl.constexpr,
         PARTIALS: tl.constexpr, EXP2: tl.constexpr, TRACKS: tl.constexpr,
         BLOCK_D: tl.constexpr, BLOCK_S: tl.constexpr):
    """Each program walks TRACKS tracks (tracks / TRACKS programs along grid axis 0), one after another, for one
    channel block. PARTIALS: dA_ptr is (tracks / TRACKS, D, S), dD_ptr (tracks / TRACKS, D), one slice per program
    (its tracks summed in registers), and dB_ptr and dC_ptr (tracks, T, NBLK, S), written with plain stores; else dA
    (D, S), dD (D,), dB, dC (tracks, T, S), atomic adds.
    HAS_H0: write dL/dh0 (a (tracks, D, S) state, as large as dA's partials); without an h0 nobody reads it."""
    nb, offs_d, offs_s, md, ms, m2, A, Dv, _ = _tile(A_ptr, D_ptr, Dm, S, HAS_D, BLOCK_D, BLOCK_S)
    if EXP2:
        A = A * 1.4426950408889634  # log2(e); _grad_step multiplies ddt back by ln(2)
    blk = tl.program_id(1)
    nblk = tl.num_programs(1)
    dA_acc = tl.zeros((BLOCK_D, BLOCK_S), dtype=tl.float32)  # summed over this program's TRACKS tracks
    dD_acc = tl.zeros((BLOCK_D,), dtype=tl.float32)
    for j in range(0, TRACKS):
        n = nb * TRACKS + j
        hoff = n * Dm * S + offs_d[:, None] * S + offs_s[None, :]
        g = _state_or_zero(dhlast_ptr, hoff, m2, HAS_DHLAST, BLOCK_D, BLOCK_S)  # dL/dh_T from the last state
        g, dA_acc, dD_acc = _walk_track(g, dA_acc, dD_acc, n, x_ptr, dt_ptr, B_ptr, C_ptr, dy_ptr, hck_ptr, h0_ptr,
                                        dx_ptr, ddt_ptr, dB_ptr, dC_ptr, A, Dv, T, Dm, S, NCK, offs_d, md, offs_s, ms,
                                        m2, blk, nblk, HAS_D, HAS_H0, CHUNK, PARTIALS, EXP2)
        if HAS_H0:
            tl.store(dh0_ptr + hoff, g, mask=m2)
    pof = nb * Dm * S + offs_d[:, None] * S + offs_s[None, :]  # this program's slice of the dA partials
    if PARTIALS:
        tl.store(dA_ptr + pof, dA_acc, mask=m2)
        if HAS_D:
            tl.store(dD_ptr + nb * Dm + offs_d, dD_acc, mask=md)
    else:
        tl.atomic_add(dA_ptr + offs_d[:, None] * S + offs_s[None, :], dA_acc, mask=m2)
        if HAS_D:
            tl.atomic_add(dD_ptr + offs_d, dD_acc, mask=md)


@triton.jit
def _update(h_ptr, x_ptr, dt_ptr, A_ptr, B_ptr, C_ptr, D_ptr, y_ptr, hout_ptr, Dm, S,
            HAS_D: tl.constexpr, BLOCK_D: tl.constexpr, BLOCK_S: tl.constexpr):
    """One recurrent step of the scan: each program reads its (BLOCK_D, S) state tile once, writes h_next and y."""
    n, offs_d, offs_s, md, ms, m2, A, Dv, hoff = _tile(A_ptr, D_ptr, Dm, S, HAS_D, BLOCK_D, BLOCK_S)
    h = tl.load(h_ptr + hoff, mask=m2, other=0.0).to(tl.float32)
    x, dt, Bt = _inputs_at(x_ptr, dt_ptr, B_ptr, n, Dm, S, offs_d, md, offs_s, ms)  # (tracks, D) rows: row = n
    Ct = tl.load(C_ptr + n * S + offs_s, mask=ms, other=0.0).to(tl.float32)
    h = _advance(h, A, x, dt, Bt, False)
    tl.store(y_ptr + n * Dm + offs_d, _readout(h, Ct, Dv, x, HAS_D), mask=md)
    tl.store(hout_ptr + hoff, h, mask=m2)


def _blocks(Dm: int, S: int, tile: int = 4096, min_d: int = 16) -> tuple[int, int]:
    """(BLOCK_D, BLOCK_S): all of S in one block, and about `tile` state elements per program, but at least `min_d`
    channels (as many as D has)."""
    bs = triton.next_power_of_2(S)
    bd = max(1, min(triton.next_power_of_2(Dm), max(min_d, tile // bs)))
    return bd, bs


def _gluon_launch(Dm: int, S: int, opts: dict, prefer_ts: int) -> tuple[int, dict]:
    """The Gluon kernels' channel block and tile constexprs + num_warps under `opts` (FWD or BWD: gluon_block_d,
    gluon_warps, gluon_vec), TS from `prefer_ts` threads a row. The default block holds about 1,024 state elements,
    32 a thread of one warp (16 channels at S = 64, as timed), and takes fewer channels rather than more states a
    thread where S is larger: at S = 256 a 16-channel tile spilled 792 B (forward) and 2,824 B (backward) of registers
    when built for sm_90."""
    bd, bs = _blocks(Dm, S, tile=1024, min_d=1)
    bd, w = opts["gluon_block_d"] or bd, opts["gluon_warps"]
    ts = ssm_gluon.threads_per_row(bs, bd, w, prefer_ts)
    return bd, dict(BLOCK_D=bd, BLOCK_S=bs, TS=ts, VEC=min(opts["gluon_vec"] or bs, bs // ts), WARPS=w, num_warps=w)


class _TritonScan(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, dt, A, B, C, D, h0, last, check):
        """last: the caller reads the last state (else the forward neither writes nor returns it: None);
        check: ValueError if dt holds NaN or inf (tested inside the forward kernel)."""
        x, dt, A, B, C = (t.contiguous() for t in (x, dt, A, B, C))
        # the first chunk's start is h0 (or zero): not stored, the backward reads h0
        chunk = training_chunk(x.shape[1], _fp32(x, dt, B, C))
        y, hlast, hck = _forward(x, dt, A, B, C, D, h0, chunk, last, check)
        empty = torch.empty(0, device=x.device)
        ctx.save_for_backward(x, dt, A, B, C, D if D is not None else empty, h0 if h0 is not None else empty, hck)
        ctx.has_d, ctx.has_h0, ctx.chunk = D is not None, h0 is not None, chunk
        return y.to(x.dtype), hlast

    @staticmethod
    def backward(ctx, dy, dhlast):
        x, dt, A, B, C, D, h0, hck = ctx.saved_tensors
        D = D if ctx.has_d else None
        grads = _backward(x, dt, A, B, C, D, h0 if ctx.has_h0 else None, hck, dy, dhlast, ctx.chunk)
        return *grads, None, None


def _fp32(*inputs: torch.Tensor) -> bool:
    """Whether every one of the inputs is fp32: the staged backward copies x, dt, B, C only then (see bwd_launch)."""
    return all(t.dtype == torch.float32 for t in inputs)


def training_chunk(T: int, fp32_inputs: bool = True) -> int:
    """The steps between the chunk starts the training forward stores for the backward: BWD["gluon_cache"] where
    the backward walks cached (the staged Gluon backward, see bwd_launch, with that chunk dividing T and the staged
    window), else CHUNK."""
    c = BWD["gluon_cache"]
    return c if _cached_walk(c, T, fp32_inputs) else CHUNK


def _cached_walk(chunk: int, T: int, fp32_inputs: bool) -> bool:
    """Whether the Gluon backward can walk chunks of `chunk` steps cached: it stages its windows (`_stage_steps`), and
    the chunk is longer than one step and divides T. training_chunk and bwd_launch (its CACHE) both ask this."""
    return bool(_gluon_backward() and chunk > 1 and T % chunk == 0 and _stage_steps(chunk, T, fp32_inputs))


def _stage_steps(chunk: int, T: int, fp32_inputs: bool) -> int:
    """The steps the Gluon backward stages a window at (BWD["gluon_stage"]), or 0 where it walks unstaged: see
    bwd_launch."""
    return BWD["gluon_stage"] if fp32_inputs and T > 1 and BWD["gluon_stage"] % chunk == 0 else 0


def bwd_launch(Dm: int, S: int, chunk: int, has_d: bool, has_dhlast: bool, has_h0: bool, n: int = 1,
               sms: int = 1, fp32_inputs: bool = True, T: int = 16) -> tuple[int, dict]:
    """The backward's channel block and its launch options (constexprs + num_warps) under BWD, for D = Dm, S and
    n tracks on a card of `sms` multiprocessors (TRACKS, the tracks a program walks: `bwd_tracks`); `_backward`
    launches with them and benchmarks/ssm_kernel_resources.py compiles them. The Gluon backward stages its inputs
    (STAGE, DB) where the window is a multiple of `chunk` and x, dt, B, C are fp32 (fp32_inputs): an asynchronous
    copy moves 4, 8 or 16 bytes, and a bf16 row of unknown alignment would be copied 2 bytes at a time (sm_90 builds
    fail), and T > 1: Triton passes a T of 1 as a constant, and the staged walk then fails to build for sm_90
    (LLVM's assertion `idx < size()` in ConvertTritonGPUToLLVM; found by the GPU check, session 43). Atomic adds
    (BWD["gluon_atomics"], or this module's backward without partials) sum in whatever order the programs run, so
    under torch.use_deterministic_algorithms(True) both backwards write partials and sum them in a fixed order."""
    deterministic = torch.are_deterministic_algorithms_enabled()
    if _gluon_backward():
        bd, tile = _gluon_launch(Dm, S, BWD, BWD["gluon_ts"])
        stage = _stage_steps(chunk, T, fp32_inputs)
        return bd, dict(HAS_D=has_d, HAS_DHLAST=has_dhlast, HAS_H0=has_h0, CHUNK=chunk,
                        TRACKS=bwd_tracks(n, triton.cdiv(Dm, bd), sms), STAGE=stage,
                        DB=BWD["gluon_stage_db"] if stage else 0, ATOMICS=0 if deterministic else BWD["gluon_atomics"],
                        CACHE=int(chunk == BWD["gluon_cache"] and _cached_walk(chunk, T, fp32_inputs)), **tile)
    bd, bs = _blocks(Dm, S, tile=2048)
    bd = BWD["block_d"] or bd
    return bd, dict(HAS_D=has_d, HAS_DHLAST=has_dhlast, HAS_H0=has_h0, CHUNK=chunk,
                    PARTIALS=BWD["partials"] or deterministic, EXP2=BWD["exp2"],
                    TRACKS=bwd_tracks(n, triton.cdiv(Dm, bd), sms), BLOCK_D=bd, BLOCK_S=bs, num_warps=BWD["num_warps"])


def bwd_kernel():
    """The backward kernel BWD selects: `ssm_gluon._bwd` or this module's `_bwd`."""
    return ssm_gluon._bwd if _gluon_backward() else _bwd


def _gluon_backward() -> bool:
    """Whether the backward is ssm_gluon's."""
    return ssm_gluon.AVAILABLE and BWD["gluon"]


def bwd_tracks(n: int, blocks: int, sms: int) -> int:
    """Tracks per backward program for `n` tracks of `blocks` channel blocks each on a card of `sms` multiprocessors:
    the largest divisor of n up to BWD["tracks"] (every program walks as many; the dA partials are one slice per
    program) that still leaves 8 programs per multiprocessor, so that a small launch keeps the card busy."""
    return max(k for k in range(1, max(1, BWD["tracks"]) + 1) if n % k == 0 and (k == 1 or n // k * blocks >= 8 * sms))


@functools.cache
def _multiprocessors(device: torch.device) -> int:
    """The card's multiprocessor count (1 off CUDA: Triton's interpreter)."""
    return torch.cuda.get_device_properties(device).multi_processor_count if device.type == "cuda" else 1


def _backward(x, dt, A, B, C, D, h0, hck, dy, dhlast, chunk: int):
    """Launch the backward on the chunk starts the forward stored (all but the first) -> the gradients of
    (x, dt, A, B, C, D, h0), each None where its input was None."""
    has_h0 = h0 is not None
    n, T, Dm = x.shape
    S = A.shape[1]
    f32 = dict(device=x.device, dtype=torch.float32)
    bd, launch = bwd_launch(Dm, S, chunk, D is not None, dhlast is not None, has_h0, n, _multiprocessors(x.device),
                            _fp32(x, dt, B, C), T)
    k = launch["TRACKS"]
    grid = (n // k, triton.cdiv(Dm, bd))
    nblk = grid[1]
    # dx and ddt in one allocation, dB and dC (or their partials) in another, summed in one call: each allocation
    # and sum costs the host more time than the GPU (benchmarks/NOTES.md, session 37)
    dx, ddt = _out(2, n, T, Dm, device=x.device).unbind(0)
    dh0 = _out(n, Dm, S, device=x.device) if has_h0 else None
    # what the backward sums by atomic adds (zero-filled first) rather than as per-program partials (each written by
    # exactly one program: no zero-fill): none (ATOMICS 0), dB, dC (1), all four (2; this module's without PARTIALS)
    atomics = launch.get("ATOMICS", 0 if launch.get("PARTIALS") else 2)
    if atomics < 2:
        dA, dD = _out(n // k, Dm, S, device=x.device), _out(n // k, Dm, device=x.device) if D is not None else None
    else:
        dA, dD = torch.zeros(Dm, S, **f32), torch.zeros(Dm, **f32)
    dBC = _out(2, n, T, nblk, S, device=x.device) if atomics == 0 else torch.zeros(2, n, T, S, **f32)
    dB, dC = dBC.unbind(0)
    dyc = dy.contiguous().float()
    dhl = dhlast.contiguous().float() if dhlast is not None else dyc
    bwd_kernel()[grid](x, dt, A, B, C, D if D is not None else x, h0 if has_h0 else x,
                       hck if hck.numel() else x, dyc, dhl, dx, ddt, dA, dB, dC,  # no stored state when T <= chunk
                       dD if dD is not None else dx, dh0 if has_h0 else dx,  # neither touched without D or h0
                       T, Dm, S, max(1, hck.shape[1]), **launch)
    if atomics < 2:
        dA, dD = dA.sum(0), dD.sum(0) if dD is not None else None
    if atomics == 0:
        dB, dC = dBC.sum(3).unbind(0)
    return (dx.to(x.dtype), ddt.to(dt.dtype), dA.to(A.dtype), dB.to(B.dtype), dC.to(C.dtype),
            dD.to(D.dtype) if D is not None else None, dh0)


def fwd_launch(Dm: int, S: int, chunk: int | None, has_d: bool, has_h0: bool, last: bool,
               check: bool = True) -> tuple[int, dict]:
    """The forward's channel block and its launch options (constexprs + num_warps) under FWD, for D = Dm, S;
    chunk None: no chunk-start states stored (no gradient); check: the in-kernel dt check. `_forward` launches
    with them and benchmarks/ssm_kernel_resources.py compiles them."""
    launch = dict(HAS_D=has_d, HAS_H0=has_h0, CHUNK=chunk or 1, SAVE=bool(chunk), STORE_LAST=last, CHECK=check)
    if _gluon_forward(chunk):
        bd, tile = _gluon_launch(Dm, S, FWD, 4)
        return bd, launch | tile
    bd, bs = _blocks(Dm, S)
    bd, w = FWD["block_d"] or bd, FWD["num_warps"]
    return bd, launch | dict(BLOCK_D=bd, BLOCK_S=bs, num_warps=w, PREFETCH=FWD["prefetch"], EXP2=FWD["exp2"])


def launch_chunk(T: int, chunk: int | None) -> int | None:
    """The chunk the forward of T steps launches with: None where it stores no chunk start (no gradient, or
    T <= chunk: the first chunk's start is never stored), so that it runs as the forward without gradients; at T = 1
    the Gluon forward that stores them does not compile for sm_90 (an assertion in Triton 3.6's
    ConvertTritonGPUToLLVM)."""
    return chunk if chunk and T > chunk else None


def _gluon_forward(chunk: int | None) -> bool:
    """Whether the forward that stores chunk starts every `chunk` steps (None: none, no gradient) is ssm_gluon's."""
    return ssm_gluon.AVAILABLE and (FWD["gluon_training"] if chunk else FWD["gluon"])


def fwd_kernel(chunk: int | None = None):
    """The forward kernel FWD selects for `chunk` (as fwd_launch's): `ssm_gluon._fwd` or this module's `_fwd` (same
    arguments)."""
    return ssm_gluon._fwd if _gluon_forward(chunk) else _fwd


def _forward(x, dt, A, B, C, D, h0, chunk: int | None, last: bool = True, check: bool = False):
    """Launch the forward on contiguous inputs -> (y fp32, last state or None, chunk-start states or None): the
    start of every chunk but the first (h0 or zero), T / chunk - 1 states a track. chunk=None: no gradient will be
    taken, so the chunk starts are neither stored nor allocated (at (512,16,512,64) with CHUNK 2 they are 470 MB,
    far more than the forward's inputs and outputs together).
    last=False: nobody reads the last state, so it is neither written nor allocated.
    check: ValueError if dt holds NaN or inf. The kernel flags it, and reading the flag waits for the kernel:
    one host sync after the launch, where a separate check's sync came before it."""
    n, T, Dm = x.shape
    S = A.shape[1]
    y, hlast = _out(n, T, Dm, device=x.device), _out(n, Dm, S, device=x.device) if last else None
    nck = triton.cdiv(T, chunk) - 1 if chunk else 1
    hck = torch.empty(n, nck, Dm, S, device=x.device, dtype=torch.float32) if chunk else None
    chunk = launch_chunk(T, chunk)
    bd, launch = fwd_launch(Dm, S, chunk, D is not None, h0 is not None, last, check)
    grid = (n, triton.cdiv(Dm, bd))
    Dc = D.contiguous() if D is not None else x
    h0c = h0.contiguous() if h0 is not None else x
    bad = _dt_flag(x.device) if check else x
    fwd_kernel(chunk)[grid](x, dt, A, B, C, Dc, h0c, y, hlast if last else x, hck if chunk else x, bad, T, Dm, S,
                            max(nck, 1), **launch)
    if check and bad.item() > 0:
        bad.zero_()  # for the next call
        raise ValueError(DT_NOT_FINITE)
    return y, hlast, hck


_DT_FLAGS: dict = {}


def _dt_flag(device: torch.device) -> torch.Tensor:
    """The dt check's flag (1,) for this device, stream and thread: zero, and kept between calls (the kernel only
    raises it, and `_forward` zeroes it again after a call that did), so that a checked call launches no fill
    kernel for it: at (128,16,256,32) the call's host time is most of its time."""
    stream = torch.cuda.current_stream(device).stream_id if device.type == "cuda" else 0
    key = (device, stream, threading.get_ident())
    if key not in _DT_FLAGS:
        _DT_FLAGS[key] = torch.zeros(1, device=device, dtype=torch.float32)
    return _DT_FLAGS[key]


def selective_scan_triton(x, dt, A, B, C, D=None, h0=None, return_last_state=False, check_finite=False):
    """Triton forward + backward; the signature and result of `selective_scan_ref` (fp32 state).
    Without a gradient to take (no input requires one, or grad mode is off) the forward alone runs,
    storing nothing for a backward. check_finite: ValueError if dt holds NaN or inf, tested in the forward."""
    inputs = (x, dt, A, B, C, D, h0)
    if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in inputs):
        y, h = _TritonScan.apply(*inputs, return_last_state, check_finite)
    else:
        y, h, _ = _forward(*(t.contiguous() for t in (x, dt, A, B, C)), D, h0, None, last=return_last_state,
                           check=check_finite)
        y = y.to(x.dtype)
    return (y, h) if return_last_state else y


def selective_state_update_triton(h, x, dt, A, B, C, D=None):
    """One fused step, no autograd (imagination, planning): the signature and result of
    `ssm_scan.selective_state_update_ref`; h_next is a new fp32 tensor, h is left as it was."""
    n, Dm = x.shape
    S = A.shape[1]
    h, x, dt, A, B, C = (t.contiguous() for t in (h, x, dt, A, B, C))
    y, h_next = _out(n, Dm, device=x.device), _out(n, Dm, S, device=x.device)
    bd, launch = update_launch(Dm, S, D is not None)
    _update[(n, triton.cdiv(Dm, bd))](h, x, dt, A, B, C, D.contiguous() if D is not None else x, y, h_next, Dm, S,
                                      **launch)
    return y.to(x.dtype), h_next


def update_launch(Dm: int, S: int, has_d: bool) -> tuple[int, dict]:
    """The one-step kernel's channel block and constexprs (Triton's default num_warps) for D = Dm, S."""
    bd, bs = _blocks(Dm, S)
    return bd, dict(HAS_D=has_d, BLOCK_D=bd, BLOCK_S=bs)


# last: ssm_gluon's kernels call this module's @triton.jit helpers (the shared math), so they must exist first
from hclsm.kernels import ssm_gluon  # noqa: E402
