"""The selective scan's forward and backward as Gluon kernels: `ssm_triton._fwd`'s and `_bwd`'s math (the backward's
step-by-step walk, its sums over programs by atomic adds or partials) with the register layout written out.

Why Gluon: Triton gives every 1-D load its own layout, so the Triton kernels move x_t, dt_t, B_t, C_t (dy_t) and
y_t (dx_t, ddt_t, dB_t, dC_t) through shared memory into and out of the (D, S) tile's row and column layouts at every
step (forward: 5 layout conversions and 13 barriers a step at (512,16,512,64); backward: 7 and 20;
benchmarks/ssm_kernel_resources.py). Here each vector is loaded straight into the slice of the tile's layout that
uses it: a thread holds BLOCK_S / TS consecutive states of a channel row and TS threads share a row, so the sums over
S are mostly in registers, and the loops have no barrier. With fp32 inputs the backward also copies each window of
a few steps of its inputs into shared memory asynchronously, the next window while it walks this one
(`_walk_track_staged`), so that its steps wait on shared memory rather than on global loads.

Triton's interpreter (TRITON_INTERPRET=1, the CPU tests) runs Triton kernels, not Gluon ones. So under it this
module's `gl` is `_InterpretedGluon`, which maps each Gluon call used here to its triton.language twin and drops the
layouts (shared memory is a list of tiles, an asynchronous copy a load and a store); the kernels' text is the one
the GPU compiles, and tests/triton_interpret_check.py checks it against the float64 reference.
"""

import triton
import triton.language as tl

# the math both kernel sets share: @triton.jit helpers, which a Gluon kernel may call (their values keep the layouts
# of the tensors passed in). ssm_triton imports this module at its end, after defining them.
from hclsm.kernels.ssm_triton import (
    _advance,
    _chunk_start,
    _decay,
    _fwd_step,
    _grad_step,
    _inputs_at,
    _walk_track,
)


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

    @staticmethod
    def SwizzledSharedLayout(*_, **__):  # noqa: N802
        return None

    @staticmethod
    def thread_barrier():
        pass

    @staticmethod
    def allocate_shared_memory(dtype, shape, layout=None):
        return _InterpretedShared([int(d) for d in shape])


class _InterpretedShared:
    """gl.allocate_shared_memory's buffer under the interpreter: the tile stored at each index of its first
    dimension (the interpreter runs a program's code once for all of its threads, so a list is the buffer). Tiles
    start as NaN, as the poisoned outputs do, so a tile read before it is written shows in the result."""

    def __init__(self, shape: list[int]):
        self.tiles = [tl.full(shape[1:], float("nan"), tl.float32) for _ in range(shape[0])]

    def index(self, i):
        return _InterpretedSharedTile(self.tiles, int(i.handle.data) if hasattr(i, "handle") else int(i))


class _InterpretedSharedTile:
    """One index of an `_InterpretedShared` buffer (what a Gluon subview's store and load do), or one row of it
    (`slice(row, 1)`, then maybe `permute([1, 0])`: a (1, width) or (width, 1) view, picked out by a masked sum, as
    the interpreter has no integer indexing of tensors)."""

    def __init__(self, tiles: list, i: int, row: int | None = None):
        self.tiles, self.i, self.row, self.transposed = tiles, i, row, False

    def slice(self, start, length, dim=0):
        return _InterpretedSharedTile(self.tiles, self.i, int(start))

    def permute(self, order):
        self.transposed = list(order) == [1, 0]
        return self

    def store(self, value):
        self.tiles[self.i] = value

    def load(self, layout=None):
        tile = self.tiles[self.i]
        if self.row is None:
            return tile
        pick = (tl.arange(0, tile.shape[0]) == self.row)[:, None]
        row = tl.sum(tl.where(pick, tile.to(tl.float32), 0.0), axis=0)
        return row[:, None] if self.transposed else row[None, :]


class _InterpretedAsyncCopy:
    """Gluon's nvidia.ampere.async_copy under the interpreter: the copy is a load and a store, done at once."""

    @staticmethod
    def async_copy_global_to_shared(smem, pointer, mask=None):
        smem.store(tl.load(pointer, mask=mask, other=0.0))

    @staticmethod
    def commit_group():
        pass

    @staticmethod
    def wait_group(num_outstanding=0):
        pass


def _same_in_triton(name: str):
    """gl.<name> as tl.<name>, looked up at each call: the interpreter swaps triton.language's functions for its
    own while a kernel runs."""
    return staticmethod(lambda *args, **kwargs: getattr(tl, name)(*args, **kwargs))


for _name in ("program_id", "num_programs", "load", "store", "max", "sum", "minimum", "atomic_max", "atomic_add",
              "zeros_like"):
    setattr(_InterpretedGluon, _name, _same_in_triton(_name))


# AVAILABLE: this Triton has Gluon (3.6, the pinned one, does). Without it the kernels below are still defined (through
# the shim, never compiled) and ssm_triton launches its own instead.
AVAILABLE = True
if triton.knobs.runtime.interpret:
    gl, async_copy = _InterpretedGluon, _InterpretedAsyncCopy
    jit = triton.jit
else:
    try:
        from triton.experimental import gluon
        from triton.experimental.gluon import language as gl
        from triton.experimental.gluon.language.nvidia.ampere import async_copy

        jit = gluon.jit
    except ImportError:
        gl, async_copy, jit, AVAILABLE = _InterpretedGluon, _InterpretedAsyncCopy, triton.jit, False


@triton.constexpr_function
def _tile_layout(TS, VEC, WARPS):
    """The register layout of the kernels' (BLOCK_D, BLOCK_S) tiles (see `_tile`); None under the interpreter."""
    return gl.BlockedLayout(size_per_thread=[1, VEC], threads_per_warp=[32 // TS, TS], warps_per_cta=[WARPS, 1],
                            order=[1, 0])


@jit
def _tile(A_ptr, D_ptr, Dm, S, HAS_D: tl.constexpr, BLOCK_D: tl.constexpr, BLOCK_S: tl.constexpr, TS: tl.constexpr,
          VEC: tl.constexpr, WARPS: tl.constexpr):
    """`ssm_triton._tile` in the kernels' layout: TS threads (a power of two dividing BLOCK_S and 32) span a channel
    row's BLOCK_S states, 32 / TS rows a warp, WARPS warps (the launch's num_warps) stacked along the channels. ->
    channel and state offsets (the layout's row and column slices) and masks, the (BLOCK_D, BLOCK_S) offsets of the
    program's tile in a (D, S) state, A scaled by log2(e) (exp(dt A) = exp2(dt A log2 e)) and D (zeros without
    one), in fp32."""
    L: gl.constexpr = _tile_layout(TS, VEC, WARPS)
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


@triton.constexpr_function
def _stage_layout(BLOCK, WARPS):
    """The layout of a window of rows of BLOCK elements copied into shared memory: runs of up to 4 elements a thread
    (one 16-byte copy in fp32) along a row; None under the interpreter."""
    vec = min(4, BLOCK)
    tc = min(32, max(1, BLOCK // vec))
    return gl.BlockedLayout(size_per_thread=[1, vec], threads_per_warp=[32 // tc, tc], warps_per_cta=[WARPS, 1],
                            order=[1, 0])


@jit
def _stage_rows(buf, ptr, n, w0, T, width, col0, BLOCK: tl.constexpr, W: tl.constexpr, LS: tl.constexpr):
    """Copy rows w0 .. w0 + W - 1 of track n's (T, width) slab at ptr, columns col0 .. col0 + BLOCK - 1, into the
    (W, BLOCK) shared buffer buf, asynchronously, as one copy (zeros past T or width)."""
    rows = w0 + gl.arange(0, W, layout=gl.SliceLayout(1, LS))
    cols = col0 + gl.arange(0, BLOCK, layout=gl.SliceLayout(0, LS))
    mask = (rows < T)[:, None] & (cols < width)[None, :]
    async_copy.async_copy_global_to_shared(buf, ptr + (n * T + rows)[:, None] * width + cols[None, :], mask)


@jit
def _channels_at(buf, i: tl.constexpr, L: tl.constexpr):
    """Row i of a staged (W, BLOCK_D) window as a channel vector (BLOCK_D,) in the tile's row slice, fp32: read as
    a (BLOCK_D, 1) column of the tile's layout, whose sum over its one column is the vector itself."""
    return gl.sum(buf.slice(i, 1, dim=0).permute([1, 0]).load(L).to(gl.float32), axis=1)


@jit
def _states_at(buf, i: tl.constexpr, L: tl.constexpr):
    """Row i of a staged (W, BLOCK_S) window as a state vector (BLOCK_S,) in the tile's column slice, fp32."""
    return gl.sum(buf.slice(i, 1, dim=0).load(L).to(gl.float32), axis=0)


@jit
def _stage_window(xs, dts, dys, bs, cs, half, x_ptr, dt_ptr, dy_ptr, B_ptr, C_ptr, n, w0, T, Dm, S, blk,
                  W: tl.constexpr, BLOCK_D: tl.constexpr, BLOCK_S: tl.constexpr, LX: tl.constexpr, LB: tl.constexpr):
    """Start copying rows w0 .. w0 + W - 1 of track n's x, dt, dy (this program's channels) and B, C into index
    `half` of the (halves, W, BLOCK) shared buffers, as one commit group."""
    _stage_rows(xs.index(half), x_ptr, n, w0, T, Dm, blk * BLOCK_D, BLOCK_D, W, LX)
    _stage_rows(dts.index(half), dt_ptr, n, w0, T, Dm, blk * BLOCK_D, BLOCK_D, W, LX)
    _stage_rows(dys.index(half), dy_ptr, n, w0, T, Dm, blk * BLOCK_D, BLOCK_D, W, LX)
    _stage_rows(bs.index(half), B_ptr, n, w0, T, S, 0, BLOCK_S, W, LB)
    _stage_rows(cs.index(half), C_ptr, n, w0, T, S, 0, BLOCK_S, W, LB)
    async_copy.commit_group()


@jit
def _walk_track_staged(g, dA_acc, dD_acc, n, xs, dts, dys, bs, cs, hbuf, x_ptr, dt_ptr, B_ptr, C_ptr, dy_ptr, hck_ptr,
                       h0_ptr, dx_ptr, ddt_ptr, dB_ptr, dC_ptr, A, Dv, T, Dm, S, NCK, offs_d, md, offs_s, ms, m2, blk,
                       nblk, HAS_D: tl.constexpr, HAS_H0: tl.constexpr, CHUNK: tl.constexpr, W: tl.constexpr,
                       BLOCK_D: tl.constexpr, BLOCK_S: tl.constexpr, L: tl.constexpr, LX: tl.constexpr,
                       LB: tl.constexpr, DB: tl.constexpr, PARTIALS: tl.constexpr, CACHE: tl.constexpr):
    """`ssm_triton._walk_track` (same result) with the step's inputs read from shared memory: walking back, each
    window of W steps (a multiple of CHUNK, so a chunk's recompute stays in its window) has its rows of x, dt, dy
    (BLOCK_D channels) and B, C (all states) copied into xs, dts, dys, bs, cs ((1 + DB, W, BLOCK) buffers) at once,
    so the steps wait on shared memory, not on global loads (37% of the stall samples of `_walk_track` on an H100,
    2026-12-24). DB: the next window is copied into the other half while this one is walked. The window's steps
    are unrolled, so that every row read has a constant index. CACHE (T a multiple of CHUNK): each chunk is
    recomputed once, at its last step, into hbuf (CHUNK - 1, BLOCK_D, BLOCK_S), and its other steps read their
    h_{t-1} back from it ((CHUNK - 1) / CHUNK advances a step, not (CHUNK - 1) / 2: at CHUNK 4, 0.75 against 1.5);
    each thread reads back only the elements it wrote, so the walk itself needs no barrier for it (the compiler's
    shared-memory analysis still adds some: 8-10 in the sm_90 build at (512,16,512,64), against 5 without it)."""
    nw = (T + W - 1) // W
    gl.thread_barrier()  # every thread is done with the last track's windows before they are overwritten
    _stage_window(xs, dts, dys, bs, cs, 0, x_ptr, dt_ptr, dy_ptr, B_ptr, C_ptr, n, (nw - 1) * W, T, Dm, S, blk, W,
                  BLOCK_D, BLOCK_S, LX, LB)
    for iw in range(0, nw):
        w0 = (nw - 1 - iw) * W
        p = iw % 2 if DB else 0
        if DB:
            if iw + 1 < nw:  # the next window into the other half, once every thread is done walking it (iw - 1)
                gl.thread_barrier()
                _stage_window(xs, dts, dys, bs, cs, 1 - p, x_ptr, dt_ptr, dy_ptr, B_ptr, C_ptr, n, w0 - W, T, Dm, S,
                              blk, W, BLOCK_D, BLOCK_S, LX, LB)
                async_copy.wait_group(1)
            else:
                async_copy.wait_group(0)
        else:
            if iw > 0:
                gl.thread_barrier()  # every thread is done with the last window before it is overwritten
                _stage_window(xs, dts, dys, bs, cs, 0, x_ptr, dt_ptr, dy_ptr, B_ptr, C_ptr, n, w0, T, Dm, S, blk, W,
                              BLOCK_D, BLOCK_S, LX, LB)
            async_copy.wait_group(0)
        gl.thread_barrier()  # every thread's copies are visible to all
        xw, dtw, dyw, bw, cw = xs.index(p), dts.index(p), dys.index(p), bs.index(p), cs.index(p)
        for k in tl.static_range(W):
            t = w0 + W - 1 - k  # the step; W - 1 - k: its row in the window (spelled out at each use: a name
            # assigned in the loop would not be a constant, and the rows' indices must be)
            if t < T:
                if CACHE and (W - 1 - k) % CHUNK != CHUNK - 1:  # h_{t-1}, stored by the chunk's last step
                    hp = hbuf.index((W - 1 - k) % CHUNK).load(L)
                else:
                    hp = _chunk_start(hck_ptr, h0_ptr, n, t // CHUNK, NCK, Dm, S, offs_d, offs_s, m2, HAS_H0)
                    for u in tl.static_range((W - 1 - k) // CHUNK * CHUNK, W - 1 - k):  # the chunk's steps before t
                        if CACHE:
                            hbuf.index(u % CHUNK).store(hp)
                        hp = _advance(hp, A, _channels_at(xw, u, L), _channels_at(dtw, u, L), _states_at(bw, u, L),
                                      True)
                x = _channels_at(xw, W - 1 - k, L)
                dt = _channels_at(dtw, W - 1 - k, L)
                dAt = _decay(A, dt, True)
                g, dA_acc, dD_acc = _grad_step(g, dA_acc, dD_acc, dAt * hp, dAt, x, dt, _states_at(bw, W - 1 - k, L),
                                               _states_at(cw, W - 1 - k, L), _channels_at(dyw, W - 1 - k, L),
                                               n * T + t, A, Dv, dx_ptr, ddt_ptr, dB_ptr, dC_ptr, Dm, S, offs_d, md,
                                               offs_s, ms, blk, nblk, HAS_D, PARTIALS, True)
    return g, dA_acc, dD_acc


@jit
def _bwd(x_ptr, dt_ptr, A_ptr, B_ptr, C_ptr, D_ptr, h0_ptr, hck_ptr, dy_ptr, dhlast_ptr,
         dx_ptr, ddt_ptr, dA_ptr, dB_ptr, dC_ptr, dD_ptr, dh0_ptr,
         T, Dm, S, NCK,
         HAS_D: tl.constexpr, HAS_DHLAST: tl.constexpr, HAS_H0: tl.constexpr, CHUNK: tl.constexpr,
         TRACKS: tl.constexpr, BLOCK_D: tl.constexpr, BLOCK_S: tl.constexpr, TS: tl.constexpr,
         VEC: tl.constexpr, WARPS: tl.constexpr, STAGE: tl.constexpr = 0, DB: tl.constexpr = 0,
         ATOMICS: tl.constexpr = 0, CACHE: tl.constexpr = 0):
    """`ssm_triton._bwd`'s step-by-step walk (same arguments less PARTIALS and EXP2, which it always uses), in
    `_tile`'s layout. ATOMICS 0: every gradient summed over programs as partials, as `ssm_triton._bwd` with
    PARTIALS; 1: dB, dC by atomic adds into (tracks, T, S), dA, dD partials; 2: all four by atomic adds, dA_ptr
    (D, S) and dD_ptr (D,). The sums over the block's channels (dB_t, dC_t) cross the rows' threads and, with more
    than one warp, the warps: at WARPS 1 they are all shuffles, no barrier."""
    nb = gl.program_id(0)
    blk = gl.program_id(1)
    nblk = gl.num_programs(1)
    offs_d, offs_s, md, ms, m2, tile, A, Dv = _tile(A_ptr, D_ptr, Dm, S, HAS_D, BLOCK_D, BLOCK_S, TS, VEC, WARPS)
    dA_acc = gl.zeros_like(A)  # summed over this program's TRACKS tracks
    dD_acc = gl.zeros_like(Dv)
    if STAGE:  # windows of STAGE steps of the inputs in shared memory (`_walk_track_staged`)
        SL: gl.constexpr = gl.SwizzledSharedLayout(1, 1, 1, [1, 0])
        xs = gl.allocate_shared_memory(x_ptr.dtype.element_ty, [1 + DB, STAGE, BLOCK_D], SL)
        dts = gl.allocate_shared_memory(dt_ptr.dtype.element_ty, [1 + DB, STAGE, BLOCK_D], SL)
        dys = gl.allocate_shared_memory(dy_ptr.dtype.element_ty, [1 + DB, STAGE, BLOCK_D], SL)
        bs = gl.allocate_shared_memory(B_ptr.dtype.element_ty, [1 + DB, STAGE, BLOCK_S], SL)
        cs = gl.allocate_shared_memory(C_ptr.dtype.element_ty, [1 + DB, STAGE, BLOCK_S], SL)
        if CACHE:  # a chunk's recomputed states (`_walk_track_staged`)
            hbuf = gl.allocate_shared_memory(gl.float32, [CHUNK - 1, BLOCK_D, BLOCK_S], SL)
        else:
            hbuf = xs  # never touched
    for j in range(0, TRACKS):
        n = nb * TRACKS + j
        hoff = n * Dm * S + tile
        if HAS_DHLAST:  # dL/dh_T from the last state
            g = gl.load(dhlast_ptr + hoff, mask=m2, other=0.0)
        else:
            g = gl.zeros_like(A)
        if STAGE:
            g, dA_acc, dD_acc = _walk_track_staged(g, dA_acc, dD_acc, n, xs, dts, dys, bs, cs, hbuf, x_ptr, dt_ptr,
                                                   B_ptr, C_ptr, dy_ptr, hck_ptr, h0_ptr, dx_ptr, ddt_ptr, dB_ptr,
                                                   dC_ptr, A, Dv, T, Dm, S, NCK, offs_d, md, offs_s, ms, m2, blk, nblk,
                                                   HAS_D, HAS_H0, CHUNK, STAGE, BLOCK_D, BLOCK_S,
                                                   _tile_layout(TS, VEC, WARPS),
                                                   _stage_layout(BLOCK_D, WARPS), _stage_layout(BLOCK_S, WARPS), DB,
                                                   ATOMICS == 0, CACHE)
        else:
            g, dA_acc, dD_acc = _walk_track(g, dA_acc, dD_acc, n, x_ptr, dt_ptr, B_ptr, C_ptr, dy_ptr, hck_ptr,
                                            h0_ptr, dx_ptr, ddt_ptr, dB_ptr, dC_ptr, A, Dv, T, Dm, S, NCK, offs_d, md,
                                            offs_s, ms, m2, blk, nblk, HAS_D, HAS_H0, CHUNK, ATOMICS == 0, True)
        if HAS_H0:
            gl.store(dh0_ptr + hoff, g, mask=m2)
    if ATOMICS == 2:  # dA (D, S) and dD (D,) added to by every program of the channel block
        gl.atomic_add(dA_ptr + tile, dA_acc, mask=m2, sem="relaxed")
        if HAS_D:
            gl.atomic_add(dD_ptr + offs_d, dD_acc, mask=md, sem="relaxed")
    else:  # this program's slice of (tracks / TRACKS, D, S) and (tracks / TRACKS, D) partials
        gl.store(dA_ptr + nb * Dm * S + tile, dA_acc, mask=m2)
        if HAS_D:
            gl.store(dD_ptr + nb * Dm + offs_d, dD_acc, mask=md)
