"""The selective scan's forward and backward as Gluon kernels: `ssm_triton._fwd`'s and `_bwd`'s math (the backward's
step-by-step walk with partial sums) with the register layout written out.

Why Gluon: Triton gives every 1-D load its own layout, so the Triton kernels move x_t, dt_t, B_t, C_t (dy_t) and
y_t (dx_t, ddt_t, dB_t, dC_t) through shared memory into and out of the (D, S) tile's row and column layouts at every
step (forward: 5 layout conversions and 13 barriers a step at (512,16,512,64); backward: 7 and 20;
benchmarks/ssm_kernel_resources.py). Here each vector is loaded straight into the slice of the tile's layout that
uses it: a thread holds BLOCK_S / TS consecutive states of a channel row and TS threads share a row, so the sums over
S are mostly in registers, and the loops have no barrier.

Triton's interpreter (TRITON_INTERPRET=1, the CPU tests) runs Triton kernels, not Gluon ones. So under it this
module's `gl` is `_InterpretedGluon`, which maps each Gluon call used here to its triton.language twin and drops the
layouts; the kernels' text is the one the GPU compiles, and tests/triton_interpret_check.py checks it against the
float64 reference.
"""

import triton
import triton.language as tl

# the math both kernel sets share: @triton.jit helpers, which a Gluon kernel may call (their values keep the layouts
# of the tensors passed in). ssm_triton imports this module at its end, after defining them.
from hclsm.kernels.ssm_triton import _fwd_step, _inputs_at, _walk_track


class _InterpretedGluon:
    """The few Gluon calls the kernels below make, as triton.language calls for Triton's interpreter; layouts are
    None (the interpreter computes on whole arrays, where a layout means nothing)."""

    constexpr = tl.constexpr
    float32 = tl.float32

    @staticmethod
    def BlockedLayout(**_):  # noqa: N802  (Gluon's name)
        return None

    @staticmethod
    def SliceLayout(*_):  # noqa: N802
        return None

    @staticmethod
    def arange(start, end, layout=None):
        return tl.arange(start, end)

    @staticmethod
    def zeros(shape, dtype, layout=None):
        return tl.zeros(shape, dtype)


def _same_in_triton(name: str):
    """gl.<name> as tl.<name>, looked up at each call: the interpreter swaps triton.language's functions for its
    own while a kernel runs."""
    return staticmethod(lambda *args, **kwargs: getattr(tl, name)(*args, **kwargs))


for _name in ("program_id", "num_programs", "load", "store", "max", "minimum", "atomic_max", "zeros_like"):
    setattr(_InterpretedGluon, _name, _same_in_triton(_name))


# AVAILABLE: this Triton has Gluon (3.6, the pinned one, does). Without it the kernels below are still defined (through
# the shim, never compiled) and ssm_triton launches its own instead.
AVAILABLE = True
if triton.knobs.runtime.interpret:
    gl = _InterpretedGluon
    jit = triton.jit
else:
    try:
        from triton.experimental import gluon
        from triton.experimental.gluon import language as gl

        jit = gluon.jit
    except ImportError:
        gl, jit, AVAILABLE = _InterpretedGluon, triton.jit, False


@jit
def _tile(A_ptr, D_ptr, Dm, S, HAS_D: tl.constexpr, BLOCK_D: tl.constexpr, BLOCK_S: tl.constexpr, TS: tl.constexpr,
          VEC: tl.constexpr, WARPS: tl.constexpr):
    """`ssm_triton._tile` in the kernels' layout: TS threads (a power of two dividing BLOCK_S and 32) span a channel
    row's BLOCK_S states, 32 / TS rows a warp, WARPS warps (the launch's num_warps) stacked along the channels. ->
    channel and state offsets (the layout's row and column slices) and masks, the (BLOCK_D, BLOCK_S) offsets of the
    program's tile in a (D, S) state, A scaled by log2(e) (exp(dt A) = exp2(dt A log2 e)) and D (zeros without
    one), in fp32."""
    L: gl.constexpr = gl.BlockedLayout(size_per_thread=[1, VEC], threads_per_warp=[32 // TS, TS],
                                       warps_per_cta=[WARPS, 1], order=[1, 0])
    offs_d = gl.program_id(1) * BLOCK_D + gl.arange(0, BLOCK_D, layout=gl.SliceLayout(1, L))
    offs_s = gl.arange(0, BLOCK_S, layout=gl.SliceLayout(0, L))
    md = offs_d < Dm
    ms = offs_s < S
    m2 = md[:, None] & ms[None, :]
    tile = offs_d[:, None] * S + offs_s[None, :]
    A = gl.load(A_ptr + tile, mask=m2, other=0.0).to(gl.float32) * 1.4426950408889634
    if HAS_D:
        Dv = gl.load(D_ptr + offs_d, mask=md, other=0.0).to(gl.float32)
    else:
        Dv = gl.zeros((BLOCK_D,), gl.float32, gl.SliceLayout(1, L))
    return offs_d, offs_s, md, ms, m2, tile, A, Dv


@jit
def _fwd(x_ptr, dt_ptr, A_ptr, B_ptr, C_ptr, D_ptr, h0_ptr, y_ptr, hlast_ptr, hck_ptr, bad_ptr,
         T, Dm, S, NCK,
         HAS_D: tl.constexpr, HAS_H0: tl.constexpr, CHUNK: tl.constexpr, SAVE: tl.constexpr,
         STORE_LAST: tl.constexpr, CHECK: tl.constexpr, BLOCK_D: tl.constexpr, BLOCK_S: tl.constexpr,
         TS: tl.constexpr, VEC: tl.constexpr, WARPS: tl.constexpr):
    """One program per (track, BLOCK_D channels), as `ssm_triton._fwd` (same arguments, same outputs; A arrives
    unscaled and is scaled by log2(e) here, for exp2), in `_tile`'s layout. Step t+1's loads are issued before step
    t's math (they do not depend on h)."""
    n = gl.program_id(0)
    offs_d, offs_s, md, ms, m2, tile, A, Dv = _tile(A_ptr, D_ptr, Dm, S, HAS_D, BLOCK_D, BLOCK_S, TS, VEC, WARPS)
    hoff = n * Dm * S + tile
    if HAS_H0:
        h = gl.load(h0_ptr + hoff, mask=m2, other=0.0).to(gl.float32)
    else:
        h = gl.zeros_like(A)
    r0 = n * T
    x, dt, Bt = _inputs_at(x_ptr, dt_ptr, B_ptr, r0, Dm, S, offs_d, md, offs_s, ms)
    Ct = gl.load(C_ptr + r0 * S + offs_s, mask=ms, other=0.0).to(gl.float32)
    nbad = gl.zeros_like(Dv)
    for t in range(0, T):
        if SAVE:  # the backward's chunk starts but the first (h0 or zero: not stored)
            if t % CHUNK == 0 and t >= CHUNK:
                gl.store(hck_ptr + (n * NCK + t // CHUNK - 1) * Dm * S + tile, h, mask=m2)
        row = r0 + t
        nxt = r0 + gl.minimum(t + 1, T - 1)
        xn, dtn, Bn = _inputs_at(x_ptr, dt_ptr, B_ptr, nxt, Dm, S, offs_d, md, offs_s, ms)
        Cn = gl.load(C_ptr + nxt * S + offs_s, mask=ms, other=0.0).to(gl.float32)
        h, nbad = _fwd_step(h, nbad, A, x, dt, Bt, Ct, Dv, y_ptr, row, Dm, offs_d, md, HAS_D, True, CHECK)
        x = xn
        dt = dtn
        Bt = Bn
        Ct = Cn
    if STORE_LAST:
        gl.store(hlast_ptr + hoff, h, mask=m2)
    if CHECK:
        gl.atomic_max(bad_ptr, gl.max(nbad, axis=0))


def threads_per_row(block_s: int, block_d: int, warps: int, prefer: int = 4) -> int:
    """TS for the kernels here: `prefer` threads a channel row (a power of two up to 32; 4: 16 states each at
    S = 64), fewer where BLOCK_S is smaller, and more where BLOCK_D is too small to give every thread of the WARPS
    warps its own row (the layout would otherwise repeat rows across threads)."""
    ts = min(prefer, block_s)
    while ts < min(32, block_s) and (32 // ts) * warps > block_d:
        ts *= 2
    return ts


@jit
def _bwd(x_ptr, dt_ptr, A_ptr, B_ptr, C_ptr, D_ptr, h0_ptr, hck_ptr, dy_ptr, dhlast_ptr,
         dx_ptr, ddt_ptr, dA_ptr, dB_ptr, dC_ptr, dD_ptr, dh0_ptr,
         T, Dm, S, NCK,
         HAS_D: tl.constexpr, HAS_DHLAST: tl.constexpr, HAS_H0: tl.constexpr, CHUNK: tl.constexpr,
         TRACKS: tl.constexpr, BLOCK_D: tl.constexpr, BLOCK_S: tl.constexpr, TS: tl.constexpr,
         VEC: tl.constexpr, WARPS: tl.constexpr):
    """`ssm_triton._bwd`'s step-by-step walk with partial sums (same arguments less PARTIALS and EXP2, which it
    always does), in `_tile`'s layout. The sums over the block's channels (dB_t, dC_t)
    cross the rows' threads and, with more than one warp, the warps: at WARPS 1 they are all shuffles, no barrier."""
    nb = gl.program_id(0)
    blk = gl.program_id(1)
    nblk = gl.num_programs(1)
    offs_d, offs_s, md, ms, m2, tile, A, Dv = _tile(A_ptr, D_ptr, Dm, S, HAS_D, BLOCK_D, BLOCK_S, TS, VEC, WARPS)
    dA_acc = gl.zeros_like(A)  # summed over this program's TRACKS tracks
    dD_acc = gl.zeros_like(Dv)
    for j in range(0, TRACKS):
        n = nb * TRACKS + j
        hoff = n * Dm * S + tile
        if HAS_DHLAST:  # dL/dh_T from the last state
            g = gl.load(dhlast_ptr + hoff, mask=m2, other=0.0)
        else:
            g = gl.zeros_like(A)
        g, dA_acc, dD_acc = _walk_track(g, dA_acc, dD_acc, n, x_ptr, dt_ptr, B_ptr, C_ptr, dy_ptr, hck_ptr, h0_ptr,
                                        dx_ptr, ddt_ptr, dB_ptr, dC_ptr, A, Dv, T, Dm, S, NCK, offs_d, md, offs_s, ms,
                                        m2, blk, nblk, HAS_D, HAS_H0, CHUNK, True, True)
        if HAS_H0:
            gl.store(dh0_ptr + hoff, g, mask=m2)
    gl.store(dA_ptr + nb * Dm * S + tile, dA_acc, mask=m2)
    if HAS_D:
        gl.store(dD_ptr + nb * Dm + offs_d, dD_acc, mask=md)
