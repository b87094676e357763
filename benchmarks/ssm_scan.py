"""Selective-scan speed on one GPU: sequential loop, its torch.compile, our Triton kernel, the memory floor.

    python benchmarks/ssm_scan.py [--no-compile | --fwd-sweep | --bwd-sweep] [--mamba-src DIR] [--out benchmarks/results]
    python benchmarks/ssm_scan.py --profile [--shape 512,16,512,64] [--bwd t1]     # one fwd+bwd's time by kernel

In one run on one card: device copy bandwidth; then for (tracks, T, D, S) in SHAPES, forward and
forward+backward times (triton.testing.do_bench, median ms) of `selective_scan_ref` (the loop),
`torch.compile(selective_scan_ref)`, and `selective_scan` (Triton on CUDA, each forward variant of
FWD_VARIANTS); the floor is the bytes the forward must move (read x, dt, B, C, A, D; write y; fp32)
divided by the measured bandwidth, and the exp floor the exps it must compute (one per track, step,
channel and state) divided by the measured exp rate. Then one recurrent step, `selective_state_update`: the PyTorch
reference, our Triton kernel and, with --mamba-src, mamba-ssm's Triton kernel.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
import triton
import triton.language as tl

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from hclsm.kernels import ssm_triton  # noqa: E402
from hclsm.kernels.ssm_scan import selective_scan, selective_scan_ref  # noqa: E402

SHAPES = [(128, 16, 256, 32), (512, 16, 512, 64), (512, 64, 512, 64), (4096, 16, 512, 64)]
FWD_DEFAULT = dict(ssm_triton.FWD)  # FWD as imported: the base use_variant changes
CHUNK_DEFAULT = ssm_triton.CHUNK  # likewise: a variant's "chunk" changes it
CACHE_DEFAULT = ssm_triton.BWD["gluon_cache"]  # the cached walk's chunk, off in the CHUNK columns


def inputs(n, T, D, S, grad=False):
    g = torch.Generator(device="cuda").manual_seed(0)
    x = torch.randn(n, T, D, device="cuda", generator=g)
    dt = torch.nn.functional.softplus(torch.randn(n, T, D, device="cuda", generator=g))
    A = -torch.rand(D, S, device="cuda", generator=g) - 0.1
    B, C = torch.randn(n, T, S, device="cuda", generator=g), torch.randn(n, T, S, device="cuda", generator=g)
    Dv = torch.randn(D, device="cuda", generator=g)
    return [t.requires_grad_(grad) for t in (x, dt, A, B, C, Dv)]


def bandwidth() -> float:
    from triton.testing import do_bench

    a = torch.empty(512 * 2**20 // 4, device="cuda")
    b = torch.empty_like(a)
    ms = do_bench(lambda: b.copy_(a))
    return 2 * a.numel() * 4 / (ms * 1e-3)  # bytes read + written per second


@triton.jit
def _exps(x_ptr, y_ptr, ITERS: tl.constexpr, BLOCK: tl.constexpr):
    offs = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
    v = tl.load(x_ptr + offs)
    for _ in range(ITERS):  # a chain per element; the many resident warps hide its latency
        v = tl.exp(v * -0.5)
    tl.store(y_ptr + offs, v)


def exp_rate(numel: int = 64 * 2**20 // 4, iters: int = 64, device: str = "cuda") -> float:
    """Measured exp throughput of the card (exps/s): the scan needs one exp per (track, step, channel,
    state), so tracks*T*D*S / this rate is a compute floor beside the memory floor."""
    from triton.testing import do_bench

    x = torch.rand(numel, device=device)
    y = torch.empty_like(x)
    ms = do_bench(lambda: _exps[(numel // 1024,)](x, y, ITERS=iters, BLOCK=1024))
    return numel * iters / (ms * 1e-3)


STEP_SHAPES = [(128, 256, 32), (512, 512, 64), (4096, 512, 64), (1800, 256, 16)]  # last: a small-preset CEM step
BWD_CHUNKS = (4, 8)  # beside the default ssm_triton.CHUNK (2 since 2026-12-17), uncached
# backward launch options beside the default (changes to ssm_triton.BWD, at the default CHUNK): ssm_triton's
# step-by-step walk (the default backward until session 39), the Gluon backward with runs of 4 states, and the Gluon
# forward in training. Each column comes with its gradients' worst relative error against the
# loop's (r["..._grad_err"]). Tried and removed (session 34, commit 1727899): a "quad" walk over chunks of 4 steps
# with their states in registers, the forward storing T / 4 states; at (512,16,512,64) on an H200 it took
# 1.14-1.74 ms forward + backward against the default's 1.05-1.19 in the same runs (benchmarks/NOTES.md, session 34).
# Removed in session 37: session 36's scan backward (two associative scans over chunks of steps held in registers,
# columns scan, scan_bd4, scan_c8: 1.08-1.10 ms as one CUDA graph on an H200 against the default's 0.81-0.87). Session 37
# also tried and removed the paired walk with prefetched loads (paired_pf_bd16: 0.850-0.870 ms as one CUDA graph
# on an H200, against the default's 0.814-0.826) and dB / dC as atomic adds (1.079 ms), and timed 8 tracks a program
# (0.809-0.825, as 4) and 4 warps (142 registers a thread, not 252, so 12 warps a multiprocessor, not 8: 1.167 ms).
# Removed in session 39: ssm_triton's paired walk (session 27; 1.000 ms as one CUDA graph against 0.809 in session 37).
# An entry's "fwd" options change ssm_triton.FWD for that column. Tried in sessions 38-39 and removed (H200,
# 2026-12-24, benchmarks/NOTES.md; as one CUDA graph at (512,16,512,64), against the Gluon backward's 0.671-0.673 ms
# after ssm_triton's training forward): the Gluon forward in training (0.733-0.822: its _fwd 0.243-0.318 ms against
# 0.182), 4 threads a row in the backward (0.926, with it), 2 warps and 32 channels (0.934), 8 channels (0.979).
BWD_VARIANTS = {"triton_bwd": {"gluon": False},  # ssm_triton's backward, the default until session 39
                "gluon_training_fwd": {"fwd": {"gluon_training": True}},  # the Gluon forward in training too
                # chunk starts every 4 steps, not 2 (at (512,16,512,64): 201 MB of them, not 470; the backward
                # recomputes 1.5 steps a step, not 0.5). A "chunk" entry sets ssm_triton.CHUNK for its column.
                "chunk4": {"chunk": 4, "gluon_cache": 0},
                # the backward's inputs read from global memory at each step (the default until session 42)
                # rather than staged in shared memory 4 steps at a time, the next window copied during this one
                "unstaged": {"gluon_stage": 0}, "stage8": {"gluon_stage": 8},
                # one staging buffer: each window copied in, then walked (the cached walk's sm_90 build: 8 barriers
                # and a loop of 2,967 instructions against 10 and 2,988 with the second buffer); H100, session 44:
                # 0.588-0.589 ms as one CUDA graph against the default's 0.577
                "single_buffer": {"gluon_stage_db": 0},
                # windows of 2 steps (uncached; H100, session 44: 0.626-0.627 ms as one CUDA graph against the
                # uncached default's 0.631; with chunks of 4 cached a window must hold a chunk)
                "stage2": {"gluon_stage": 2},
                # per-program partials of dA, dD, dB, dC written and summed after the launch (the default until
                # session 43: at (512,16,512,64) the dB, dC partials are 134 MB), or of dA, dD only, dB and dC added
                # into their (tracks, T, S) buffers by relaxed atomic adds (the default adds all four)
                "partials": {"gluon_atomics": 0}, "atomic_bc": {"gluon_atomics": 1},
                # 4 tracks a backward program (the default until session 43), not 8 (with the cached walk, H100,
                # session 44: 0.582 ms against 0.577)
                "tracks4": {"tracks": 4},
                # each chunk recomputed once into shared memory by its last step (the default since session 44, at
                # 4 steps a chunk: 201 MB of chunk starts at (512,16,512,64), not 470; 0.75 advances a step, not
                # 1.5): off (CHUNK 2, the default until then), at 2 steps, and at 8 in windows of 8 (one chunk start
                # stored at T = 16; 0.875 advances a step)
                "uncached": {"gluon_cache": 0}, "cache_c2": {"gluon_cache": 2},
                "cache_c8": {"gluon_cache": 8, "gluon_stage": 8}, "cache_c4_s8": {"gluon_cache": 4, "gluon_stage": 8}}
# Tried in session 41 and removed (benchmarks/NOTES.md; --profile at (512,16,512,64) as one CUDA graph, against the
# default in the same run; the code as timed: benchmarks/results/default_2026-12-24/session41/variants_as_timed.diff):
# the Gluon backward capped at 200 / 168 / 128 registers (10 / 12 / 16 warps a multiprocessor, spilling 104-464 B),
# H100: 0.856 / 1.012 / 1.587 ms against 0.747; each chunk recomputed once into shared memory (states, or states and
# decays) at CHUNK 2, 4, 8, H200: 0.684-0.757 against 0.671-0.673 (H100, states at CHUNK 4: 0.727 against 0.747); the
# next row's inputs loaded at the top of each step, H200: 0.676 against the walk without h_t's 0.646 (now the default);
# 2 / 4 channel blocks walked by one program into one dB, dC partial slot (each later block adding to what the earlier
# wrote; blocks_as_timed.diff), H200: 0.764 / 0.771 against 0.652 (the partial sums 0.038 against 0.055 ms, but the
# step's read-back made the backward 0.515 against 0.387).
# Tried in session 42 and removed (benchmarks/NOTES.md; the code as timed: benchmarks/results/default_2026-12-24/
# session42/*.diff): the backward running the forward again instead of reading stored chunk starts (the training
# forward then stores none), keeping them in a scratch of one track a program or in shared memory, H200: 0.717 /
# 0.748-0.760 ms against 0.653; runs of 4 states with session 41's step, H200: 0.712 against 0.653; staging windows
# of 16 steps (1.62 ms on the H100: its unrolled window spills) and 8 with the second buffer (0.756-0.759).
# Tried in session 43 and removed (the code as timed: benchmarks/results/default_2026-12-24/session43/
# stage_h_as_timed.diff): the window's chunk starts copied into shared memory with its inputs, H100: 0.659 ms against
# 0.636 (40 B spilled; 0.647 at CHUNK 4).
# forward variants beside the default (changes to ssm_triton.FWD; the forward without gradients is ssm_gluon's since
# session 39): ssm_triton's forward (the default until then), and the Gluon forward with each thread's 16 states in
# one run (session 38's layout) rather than runs of 4
FWD_VARIANTS = {"ours": {}, "triton": {"gluon": False}, "gluon_v16": {"gluon_vec": None}}


# gluon: the Gluon forward (always exp2: its exp2 False rows are not run)
SWEEP = {"block_d": (16, 32, 64, 128), "num_warps": (1, 2, 4, 8), "exp2": (False, True), "gluon": (False, True)}


def profile_breakdown(shape, out: str | None) -> None:
    """--profile: the GPU time of one forward + backward with fresh gradients (``fresh_step``, no dt check) split by
    kernel (torch.profiler, 10 rounds after 3 untimed), for the default backward and each variant left in
    BWD_VARIANTS, beside its host time, its wall time and the time of its replay as one CUDA graph (`host_and_graph`);
    writes ssm_scan_profile.{json,md}. Says where the time beyond the two scan kernels goes (the partial sums, the
    loss's sum, the gradient buffers, and the host launching them: H200, 2026-12-24, the kernels summed to 0.88 ms per
    round where do_bench timed 1.01)."""
    from torch.profiler import ProfilerActivity, profile

    bwd_default = dict(ssm_triton.BWD)
    xg = inputs(*shape, grad=True)
    result, md = {"shape": list(shape), "variants": {}}, []
    for name, opts in {"default": {}, **BWD_VARIANTS}.items():
        use_variant(opts, bwd_default)
        for _ in range(3):  # compile and warm up outside the profile
            fresh_step(selective_scan, xg, check_finite=False)
        torch.cuda.synchronize()
        with profile(activities=[ProfilerActivity.CUDA]) as prof:
            for _ in range(10):
                fresh_step(selective_scan, xg, check_finite=False)
            torch.cuda.synchronize()
        # the kernels' own rows (the operators' rows hold their kernels' time again)
        kernels = [e for e in prof.key_averages() if e.device_type == torch.autograd.DeviceType.CUDA]
        rows = sorted(((e.key, e.device_time_total / 10 / 1e3, e.count // 10) for e in kernels), key=lambda r: -r[1])
        times = host_and_graph(lambda: fresh_step(selective_scan, xg, check_finite=False))
        result["variants"][name] = {"kernels": [{"kernel": k, "ms_per_round": t, "calls_per_round": c}
                                                for k, t, c in rows], **times}
        md += [f"### {name}: {sum(t for _, t, _ in rows):.3f} ms of kernels per round; host {times['host_ms']:.3f} ms "
               f"a call, wall {times['wall_ms']:.3f} ms a call, one CUDA graph {times['graph_ms']:.3f} ms"
               + (f" ({times['graph_error']})" if "graph_error" in times else ""), "",
               "| kernel | ms per round | calls per round |", "|---|---|---|"]
        md += [f"| `{k[:80]}` | {t:.4f} | {c} |" for k, t, c in rows[:12]] + [""]
    use_variant({}, bwd_default)
    write_result("ssm_scan_profile", result, "\n".join([
        f"GPU time of forward + backward at {tuple(shape)} by kernel (torch.profiler, fresh gradients, no dt check); "
        "host: the CPU's time to issue one call (20 calls, no wait for the GPU); wall: the same 20 calls until the GPU "
        "is done; one CUDA graph: the call captured once and replayed (do_bench), its GPU time without the host",
        "", *md]), out)


def host_and_graph(fn, calls: int = 20) -> dict:
    """fn's host time (ms a call: the CPU issuing `calls` calls, not waiting for the GPU), wall time (the same calls
    until the GPU has run them) and, captured once as a CUDA graph, the replay's time (do_bench): where wall exceeds
    the kernels' sum and the graph's time, the GPU waits for the host. graph_ms is NaN (graph_error says why) if fn
    cannot be captured."""
    import time

    from triton.testing import do_bench

    torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    t1 = time.perf_counter()
    torch.cuda.synchronize()
    t2 = time.perf_counter()
    out = {"host_ms": (t1 - t0) * 1e3 / calls, "wall_ms": (t2 - t0) * 1e3 / calls, "graph_ms": float("nan")}
    try:
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):  # warm-up on a side stream, as capture needs
            for _ in range(3):
                fn()
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            fn()
        out["graph_ms"] = do_bench(graph.replay)
    except Exception as e:  # noqa: BLE001 - reported beside the other numbers, not fatal
        out["graph_error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:120]}"
    return out


def record_graph(r: dict, key: str, fn) -> None:
    """r[key + "_graph_fwdbwd_ms"] and r[key + "_host_fwdbwd_ms"]: fn's `host_and_graph` times (and, where the
    capture failed, r[key + "_graph_error"])."""
    t = host_and_graph(fn)
    r[f"{key}_graph_fwdbwd_ms"], r[f"{key}_host_fwdbwd_ms"] = t["graph_ms"], t["host_ms"]
    if "graph_error" in t:
        r[f"{key}_graph_error"] = t["graph_error"]


def use_variant(opts: dict, bwd_default: dict) -> None:
    """Set ssm_triton.BWD to bwd_default changed by a BWD_VARIANTS entry, ssm_triton.FWD to its defaults changed
    by the entry's "fwd" options, and ssm_triton.CHUNK to its "chunk" (default: the module's)."""
    opts = dict(opts)
    ssm_triton.FWD.update({**FWD_DEFAULT, **opts.pop("fwd", {})})
    ssm_triton.CHUNK = opts.pop("chunk", CHUNK_DEFAULT)
    ssm_triton.BWD.update({**bwd_default, **opts})


def fwd_sweep(out: str | None) -> None:
    """--fwd-sweep: the forward (no gradient, check_finite=False) at every shape for each launch option in
    SWEEP, with its max abs error against the reference; writes ssm_scan_fwd_sweep.{json,md}."""
    import itertools

    from triton.testing import do_bench

    default = dict(ssm_triton.FWD)
    rows, result = [], {"sweep": SWEEP, "default": default, "shapes": []}
    headline = (512, 16, 512, 64)  # first: the shape the targets name, in case the run is cut short
    for n, T, D, S in [headline] + [s for s in SHAPES if s != headline]:
        xs = inputs(n, T, D, S)
        y_ref = selective_scan_ref(*xs, check_finite=False)
        r = {"shape": [n, T, D, S], "configs": []}
        for bd, w, e2, gluon in itertools.product(*SWEEP.values()):
            if gluon and not e2:
                continue
            ssm_triton.FWD.update(block_d=bd, num_warps=w, gluon_block_d=bd, gluon_warps=w, exp2=e2, gluon=gluon)
            try:
                err = float((selective_scan(*xs, check_finite=False) - y_ref).abs().max())
                t = do_bench(lambda a=xs: selective_scan(*a, check_finite=False))
            except Exception as ex:  # a launch the card cannot fit (registers, shared memory) is a row, not the end
                print(f"{bd, w, e2} at {n, T, D, S} failed: {type(ex).__name__}: {str(ex)[:200]}", flush=True)
                err, t = float("nan"), float("nan")
            r["configs"].append({"block_d": bd, "num_warps": w, "exp2": e2, "gluon": gluon, "fwd_ms": t,
                                 "max_abs_err": err})
        ssm_triton.FWD.update(default)
        r["default_fwd_ms"] = do_bench(lambda a=xs: selective_scan(*a, check_finite=False))
        ok = [c for c in r["configs"] if c["fwd_ms"] == c["fwd_ms"]]
        best = min(ok, key=lambda c: c["fwd_ms"])
        r["best"] = best
        result["shapes"].append(r)
        rows.append(f"| {n},{T},{D},{S} | {r['default_fwd_ms']:.4f} | {best['fwd_ms']:.4f} | block_d {best['block_d']}, "
                    f"{best['num_warps']} warps, exp2 {best['exp2']}, gluon {best['gluon']} | {best['max_abs_err']:.1e} | "
                    + ", ".join(f"{c['block_d']}/{c['num_warps']}/{'g' if c['gluon'] else 'e2' if c['exp2'] else 'e'}: "
                                f"{c['fwd_ms']:.3f}" for c in sorted(ok, key=lambda c: c["fwd_ms"])[:6]) + " |")
        md = "\n".join([f"Forward launch sweep (median ms, do_bench, check_finite=False); default {default}", "",
                        "| tracks,T,D,S | default | best | best option | its max abs err | six fastest "
                        "(block_d/warps/exp, e2 or g: Gluon) |",
                        "|---|---|---|---|---|---|", *rows])
        write_result("ssm_scan_fwd_sweep", result, md, out)  # after every shape, as the main run does


BWD_SWEEP = {"block_d": (16, 32, 64), "num_warps": (2, 4, 8), "partials": (False, True), "chunk": (2, 4, 8)}


def fresh_step(fn, xg, **kw) -> None:
    """fn(*xg, **kw).sum().backward() with every input's gradient dropped first, as a training step after
    ``zero_grad(set_to_none=True)`` has it: no accumulation kernels into earlier gradients (the other fwd+bwd
    columns keep them, as they have since 2026-12-14)."""
    for t in xg:
        t.grad = None
    fn(*xg, **kw).sum().backward()


def grads(fn, xg) -> list:
    """The gradients of fn(*xg).sum() for every input of xg, computed afresh (earlier ones dropped)."""
    fresh_step(fn, xg)
    return [t.grad.clone() for t in xg]


def grad_err(fn, xg, g_ref) -> float:
    """The worst relative error (max |diff| / max |reference|, over the inputs) of fn's gradients against g_ref."""
    return max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(grads(fn, xg), g_ref, strict=True))


def bwd_sweep(out: str | None) -> None:
    """--bwd-sweep: forward + backward (``y.sum().backward()``, the forward's defaults) at every shape for each
    backward launch option in BWD_SWEEP, beside the loop with autograd, with the worst relative error of the
    gradients against the reference's; writes ssm_scan_bwd_sweep.{json,md}."""
    import itertools

    from triton.testing import do_bench

    default = dict(ssm_triton.BWD)
    rows, result = [], {"sweep": BWD_SWEEP, "default": default | {"chunk": CHUNK_DEFAULT}, "shapes": []}
    headline = (512, 16, 512, 64)
    for n, T, D, S in [headline] + [s for s in SHAPES if s != headline]:
        xg = inputs(n, T, D, S, grad=True)
        g_ref = grads(selective_scan_ref, xg)
        r = {"shape": [n, T, D, S], "configs": [],
             "loop_fwdbwd_ms": do_bench(lambda a=xg: selective_scan_ref(*a).sum().backward())}
        for bd, w, part, ck in itertools.product(*BWD_SWEEP.values()):
            ssm_triton.BWD.update(block_d=bd, num_warps=w, partials=part, gluon_cache=0)  # CHUNK ck, uncached
            ssm_triton.CHUNK = ck
            try:
                err = grad_err(selective_scan, xg, g_ref)
                t_ms = do_bench(lambda a=xg: selective_scan(*a).sum().backward())
            except Exception as ex:  # a launch the card cannot fit is a row, not the end
                print(f"{bd, w, part, ck} at {n, T, D, S} failed: {type(ex).__name__}: {str(ex)[:200]}", flush=True)
                err, t_ms = float("nan"), float("nan")
            r["configs"].append({"block_d": bd, "num_warps": w, "partials": part, "chunk": ck, "fwdbwd_ms": t_ms,
                                 "max_rel_err": err})
        ssm_triton.BWD.update(default)
        ssm_triton.CHUNK = CHUNK_DEFAULT
        r["default_fwdbwd_ms"] = do_bench(lambda a=xg: selective_scan(*a).sum().backward())
        ok = [c for c in r["configs"] if c["fwdbwd_ms"] == c["fwdbwd_ms"]]
        r["best"] = best = min(ok, key=lambda c: c["fwdbwd_ms"])
        result["shapes"].append(r)
        rows.append(f"| {n},{T},{D},{S} | {r['loop_fwdbwd_ms']:.3f} | {r['default_fwdbwd_ms']:.3f} "
                    f"({r['loop_fwdbwd_ms'] / r['default_fwdbwd_ms']:.0f}x) | {best['fwdbwd_ms']:.3f} "
                    f"({r['loop_fwdbwd_ms'] / best['fwdbwd_ms']:.0f}x) | block_d {best['block_d']}, {best['num_warps']} "
                    f"warps, partials {best['partials']}, chunk {best['chunk']} | {best['max_rel_err']:.1e} | "
                    + ", ".join(f"{c['block_d']}/{c['num_warps']}/{'p' if c['partials'] else 'a'}/{c['chunk']}: "
                                f"{c['fwdbwd_ms']:.3f}" for c in sorted(ok, key=lambda c: c["fwdbwd_ms"])[:6]) + " |")
        md = "\n".join([f"Forward + backward launch sweep (median ms, do_bench); default {result['default']}", "",
                        "| tracks,T,D,S | loop fwd+bwd | default | best | best option | its max rel err (grads) | "
                        "six fastest (block_d/warps/partials or atomics/chunk) |", "|---|---|---|---|---|---|---|", *rows])
        write_result("ssm_scan_bwd_sweep", result, md, out)  # after every shape


def load_mamba_state_update(src: str):
    """mamba-ssm's Triton `selective_state_update`, imported from its unpacked source release without
    building or importing its CUDA extensions (scripts/fetch_peer.sh): the package's __init__ (which
    loads them) is replaced by a bare namespace."""
    import importlib
    import types

    pkg = types.ModuleType("mamba_ssm")
    pkg.__path__ = [str(Path(src) / "mamba_ssm")]
    sys.modules["mamba_ssm"] = pkg
    return importlib.import_module("mamba_ssm.ops.triton.selective_state_update").selective_state_update


def step_inputs(n, D, S):
    g = torch.Generator(device="cuda").manual_seed(1)
    h = torch.randn(n, D, S, device="cuda", generator=g)
    x = torch.randn(n, D, device="cuda", generator=g)
    dt = torch.nn.functional.softplus(torch.randn(n, D, device="cuda", generator=g))
    A = -torch.rand(D, S, device="cuda", generator=g) - 0.1
    B, C = torch.randn(n, S, device="cuda", generator=g), torch.randn(n, S, device="cuda", generator=g)
    return h, x, dt, A, B, C, torch.randn(D, device="cuda", generator=g)


def markdown(result: dict) -> str:
    """The results table (scan shapes, then one-step shapes) from a result dict."""
    bw = result["copy_bandwidth_TBps"] * 1e12
    rows = []
    for r in result["shapes"]:
        n, T, D, S = r["shape"]
        best = min(r[f"{v}_fwd_ms"] for v in FWD_VARIANTS)
        rows.append(f"| {n},{T},{D},{S} | {r['floor_ms']:.4f} | {r.get('exp_floor_ms', float('nan')):.4f} | "
                    f"{r['loop_fwd_ms']:.3f} | "
                    f"{r.get('compiled_fwd_ms', float('nan')):.3f} | "
                    + " | ".join(f"{r[f'{v}_fwd_ms']:.4f}" for v in FWD_VARIANTS)
                    + f" | {r['loop_fwd_ms'] / best:.0f}x loop, {best / r['floor_ms']:.1f}x floor | "
                    + " | ".join(f"{r.get(f'{v}_unchecked_fwd_ms', float('nan')):.4f}" for v in FWD_VARIANTS) + " | "
                    f"{r['loop_fwdbwd_ms']:.3f} | {r.get('compiled_fwdbwd_ms', float('nan')):.3f} | "
                    f"{r['ours_fwdbwd_ms']:.3f} ({r['loop_fwdbwd_ms'] / r['ours_fwdbwd_ms']:.0f}x loop) | "
                    + " | ".join(f"{r.get(f'ours_chunk{c}_fwdbwd_ms', float('nan')):.3f}" for c in BWD_CHUNKS) + " | "
                    + f"{r.get('ours_unchecked_fwdbwd_ms', float('nan')):.3f} | "
                    + " | ".join(f"{r.get(f'ours_{v}_unchecked_fwdbwd_ms', float('nan')):.3f} "
                                 f"({r.get(f'ours_{v}_grad_err', float('nan')):.0e})" for v in BWD_VARIANTS) + " |")
    nan = float("nan")
    frows = [f"| {n},{T},{D},{S} | {r.get('loop_fresh_fwdbwd_ms', nan):.3f} | "
             + " | ".join(f"{r.get(k, nan):.3f} ({r.get('loop_fresh_fwdbwd_ms', nan) / r.get(k, nan):.0f}x)"
                          for k in ["ours_unchecked_fresh_fwdbwd_ms"]
                          + [f"ours_{v}_unchecked_fresh_fwdbwd_ms" for v in BWD_VARIANTS]) + " |"
             for r in result["shapes"] for n, T, D, S in [r["shape"]]]
    keys = ["ours"] + [f"ours_{v}" for v in BWD_VARIANTS]
    grows = [f"| {n},{T},{D},{S} | {r.get('loop_graph_fwdbwd_ms', nan):.3f} | "
             + " | ".join(f"{r.get(f'{k}_graph_fwdbwd_ms', nan):.3f} "
                          f"({r.get('loop_graph_fwdbwd_ms', nan) / r.get(f'{k}_graph_fwdbwd_ms', nan):.0f}x)"
                          for k in keys) + " |"
             + f"\n| {n},{T},{D},{S}, host | {r.get('loop_host_fwdbwd_ms', nan):.3f} | "
             + " | ".join(f"{r.get(f'{k}_host_fwdbwd_ms', nan):.3f}" for k in keys) + " |"
             for r in result["shapes"] for n, T, D, S in [r["shape"]]]
    srows = [f"| {n},{D},{S} | {r['floor_ms']:.4f} | {r['ref_ms']:.4f} | {r['ours_ms']:.4f} "
             f"({r['ref_ms'] / r['ours_ms']:.1f}x) | {r.get('mamba_ms', float('nan')):.4f} |"
             for r in result["step_shapes"] for n, D, S in [r["shape"]]]
    md = "\n".join([
        f"copy bandwidth {bw / 1e12:.2f} TB/s; exp rate {result.get('exp_rate_per_s', float('nan')) / 1e12:.2f} T/s "
        f"(exp floor = tracks*T*D*S exps at that rate). Scan: median ms of triton.testing.do_bench; forward variants "
        f"{FWD_VARIANTS}",
        "", "| tracks,T,D,S | floor | exp floor | loop fwd | compiled fwd | " + " | ".join(f"{v} fwd" for v in FWD_VARIANTS)
        + " | best fwd | " + " | ".join(f"{v} fwd, check_finite=False" for v in FWD_VARIANTS) + " | loop fwd+bwd | compiled fwd+bwd | ours fwd+bwd (default CHUNK) | "
        + " | ".join(f"CHUNK {c}" for c in BWD_CHUNKS) + " | ours fwd+bwd, check_finite=False | "
        + " | ".join(f"{v} fwd+bwd, check_finite=False (grads' max rel err)" for v in BWD_VARIANTS) + " |",
        "|---" * (10 + 2 * len(FWD_VARIANTS) + len(BWD_CHUNKS) + len(BWD_VARIANTS)) + "|", *rows,
        "", "Forward + backward with fresh gradients (each input's .grad dropped before every call, as after "
        "`zero_grad(set_to_none=True)`; the table above accumulates into them), check_finite=False, ms (x the loop's):",
        "", "| tracks,T,D,S | loop | ours (default) | " + " | ".join(BWD_VARIANTS) + " |",
        "|---" * (3 + len(BWD_VARIANTS)) + "|", *frows,
        "", "The same captured once as a CUDA graph and replayed (do_bench): the GPU's time without the host's, ms (x the "
        "loop's, also as a graph); below each, the host's time to issue one call (`host_and_graph`):", "",
        "| tracks,T,D,S | loop | ours (default) | " + " | ".join(BWD_VARIANTS) + " |",
        "|---" * (3 + len(BWD_VARIANTS)) + "|", *grows,
        "", "One recurrent step, `selective_state_update` (ms; mamba-ssm's updates its state in place):", "",
        "| tracks,D,S | floor | PyTorch reference | ours (Triton) | mamba-ssm Triton |", "|---|---|---|---|---|",
        *srows])
    return md


def shape_arg(text: str) -> tuple[int, int, int, int]:
    """A command-line shape "TRACKS,T,D,S": four positive integers (--once; ssm_kernel_resources.py --shape)."""
    try:
        vals = tuple(int(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 4 or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"a shape is four positive integers TRACKS,T,D,S, got {text!r}")
    return vals


def main() -> None:
    from triton.testing import do_bench

    from hclsm.kernels.ssm_scan import selective_state_update, selective_state_update_ref

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--no-compile", action="store_true")
    p.add_argument("--compile-shapes", choices=("all", "headline"), default="all",
                   help="headline: the torch.compile columns only at (512,16,512,64), the shape the targets name "
                        "(compiling the unrolled loop takes about a minute per shape)")
    p.add_argument("--mamba-src", default=None, help="unpacked mamba-ssm source release (scripts/fetch_peer.sh)")
    p.add_argument("--fwd-sweep", action="store_true", help="only time the forward's launch options (SWEEP)")
    p.add_argument("--bwd-sweep", action="store_true", help="only time the backward's launch options (BWD_SWEEP)")
    p.add_argument("--once", type=shape_arg, default=None, metavar="TRACKS,T,D,S",
                   help="only run forward + backward 3 times at this shape, untimed: a target for a profiler "
                        "(ncu --launch-skip 2 --launch-count 2 -k regex:'^_(fwd|bwd)$' catches the second round)")
    p.add_argument("--profile", action="store_true",
                   help="only split one forward + backward's GPU time by kernel (torch.profiler) at the first --shape "
                        "(default 512,16,512,64), for the default backward and the --bwd variants")
    p.add_argument("--shape", type=shape_arg, action="append", default=None, metavar="TRACKS,T,D,S",
                   help="time only this scan shape (repeatable; default: all of SHAPES, then the one-step shapes, "
                        "which a --shape run leaves out)")
    p.add_argument("--bwd", default=None, metavar="NAME[,NAME...]",
                   help=f"backward variants of BWD_VARIANTS ({', '.join(BWD_VARIANTS)}): with --once, the one run "
                        "instead of the default; else the only ones timed beside it (default: all)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    chosen = args.bwd.split(",") if args.bwd else list(BWD_VARIANTS)
    bad = [v for v in chosen if v not in BWD_VARIANTS]
    if bad or (args.once and len(chosen) > 1 and args.bwd):
        p.error(f"--bwd {args.bwd!r}: give {'one name' if args.once else 'names'} of BWD_VARIANTS: "
                f"{', '.join(BWD_VARIANTS)}")
    for v in set(BWD_VARIANTS) - set(chosen):  # the markdown's columns follow BWD_VARIANTS
        del BWD_VARIANTS[v]
    if not torch.cuda.is_available():
        raise SystemExit("benchmarks/ssm_scan.py measures GPU kernels: run it on a CUDA machine")
    if args.once:
        use_variant(BWD_VARIANTS[args.bwd] if args.bwd else {}, dict(ssm_triton.BWD))
        xg = inputs(*args.once, grad=True)
        for _ in range(3):
            selective_scan(*xg, check_finite=False).sum().backward()
        torch.cuda.synchronize()
        return None
    if args.profile:
        return profile_breakdown(args.shape[0] if args.shape else (512, 16, 512, 64), args.out)
    if args.fwd_sweep:
        return fwd_sweep(args.out)
    if args.bwd_sweep:
        return bwd_sweep(args.out)
    bwd_default = dict(ssm_triton.BWD)
    bw = bandwidth()
    try:
        er = exp_rate()
    except Exception as e:  # the compute floor is a side column: never lose the run to it
        print(f"exp rate failed: {type(e).__name__}: {str(e)[:300]}", flush=True)
        er = float("nan")
    compiled = None if args.no_compile else torch.compile(selective_scan_ref)
    result = {"copy_bandwidth_TBps": bw / 1e12, "exp_rate_per_s": er, "shapes": [], "step_shapes": [], "fwd_variants": FWD_VARIANTS}
    mamba = load_mamba_state_update(args.mamba_src) if args.mamba_src else None

    def ms(fn, name):
        try:
            return do_bench(fn)
        except Exception as e:  # a failed column is reported, not fatal: the others still get measured
            print(f"{name} failed: {type(e).__name__}: {str(e)[:300]}", flush=True)
            return float("nan")

    def report():
        write_result("ssm_scan", result, markdown(result), args.out)

    for n, T, D, S in args.shape or SHAPES:
        floor = (4 * (2 * n * T * D + 2 * n * T * S + D * S + D) + 4 * n * T * D) / bw * 1e3
        r = {"shape": [n, T, D, S], "floor_ms": floor, "exp_floor_ms": n * T * D * S / er * 1e3}
        fns = {"loop": selective_scan_ref, "ours": selective_scan}
        if compiled is not None and (args.compile_shapes == "all" or (n, T, D, S) == (512, 16, 512, 64)):
            fns["compiled"] = compiled
        for name, fn in fns.items():
            xs = inputs(n, T, D, S)
            if name == "ours":
                for v, opts in FWD_VARIANTS.items():
                    ssm_triton.FWD.update({**FWD_DEFAULT, **opts})
                    r[f"{v}_fwd_ms"] = ms(lambda f=fn, a=xs: f(*a), f"{v} fwd {r['shape']}")
                    # the same without the NaN test of dt (a reduction + host sync per call)
                    r[f"{v}_unchecked_fwd_ms"] = ms(lambda f=fn, a=xs: f(*a, check_finite=False),
                                                    f"{v} unchecked {r['shape']}")
                ssm_triton.FWD.update(FWD_DEFAULT)
            else:
                r[f"{name}_fwd_ms"] = ms(lambda f=fn, a=xs: f(*a), f"{name} fwd {r['shape']}")
            xg = inputs(n, T, D, S, grad=True)
            r[f"{name}_fwdbwd_ms"] = ms(lambda f=fn, a=xg: f(*a).sum().backward(), f"{name} fwd+bwd {r['shape']}")
            if name == "ours":  # the backward's recompute span, its launch variants, and the kernels without the dt check
                for c in BWD_CHUNKS:  # uncached (the cached walk sets its own chunk: `training_chunk`)
                    ssm_triton.CHUNK, ssm_triton.BWD["gluon_cache"] = c, 0
                    r[f"ours_chunk{c}_fwdbwd_ms"] = ms(lambda f=fn, a=xg: f(*a).sum().backward(), f"chunk {c}")
                ssm_triton.CHUNK, ssm_triton.BWD["gluon_cache"] = CHUNK_DEFAULT, CACHE_DEFAULT
                r["ours_unchecked_fwdbwd_ms"] = ms(lambda f=fn, a=xg: f(*a, check_finite=False).sum().backward(),
                                                   "unchecked fwd+bwd")
                # the fresh-gradient columns: the loop, the default and (below) every backward variant
                r["loop_fresh_fwdbwd_ms"] = ms(lambda a=xg: fresh_step(selective_scan_ref, a), "loop fresh fwd+bwd")
                r["ours_unchecked_fresh_fwdbwd_ms"] = ms(lambda f=fn, a=xg: fresh_step(f, a, check_finite=False),
                                                         "unchecked fresh fwd+bwd")
                # the same as one CUDA graph (the GPU's time without the host's) and the host's time a call
                # (the loop without its dt check: reading the check's result waits for the GPU, which a capture refuses)
                record_graph(r, "loop", lambda a=xg: fresh_step(selective_scan_ref, a, check_finite=False))
                record_graph(r, "ours", lambda f=fn, a=xg: fresh_step(f, a, check_finite=False))
                g_ref = grads(selective_scan_ref, xg)
                for v, opts in BWD_VARIANTS.items():
                    use_variant(opts, bwd_default)
                    try:
                        r[f"ours_{v}_grad_err"] = grad_err(fn, xg, g_ref)
                    except Exception as e:  # reported as NaN beside a NaN time, like a failed column
                        print(f"{v} gradients failed: {type(e).__name__}: {str(e)[:300]}", flush=True)
                        r[f"ours_{v}_grad_err"] = float("nan")
                    r[f"ours_{v}_unchecked_fwdbwd_ms"] = ms(
                        lambda f=fn, a=xg: f(*a, check_finite=False).sum().backward(), f"{v} fwd+bwd")
                    r[f"ours_{v}_unchecked_fresh_fwdbwd_ms"] = ms(
                        lambda f=fn, a=xg: fresh_step(f, a, check_finite=False), f"{v} fresh fwd+bwd")
                    record_graph(r, f"ours_{v}", lambda f=fn, a=xg: fresh_step(f, a, check_finite=False))
                use_variant({}, bwd_default)
        result["shapes"].append(r)
        report()  # after every shape: a run cut short still leaves what it measured

    with torch.no_grad():
        for n, D, S in [] if args.shape else STEP_SHAPES:
            a = step_inputs(n, D, S)
            r = {"shape": [n, D, S], "floor_ms": 4 * (2 * n * D * S + 4 * n * D + 2 * n * S + D * S + D) / bw * 1e3,
                 "ref_ms": ms(lambda a=a: selective_state_update_ref(*a, check_finite=False), f"ref step {n, D, S}"),
                 "ours_ms": ms(lambda a=a: selective_state_update(*a, check_finite=False), f"ours step {n, D, S}")}
            y_ref, h_ref = selective_state_update_ref(*a)
            y, h = selective_state_update(*a)
            r["ours_max_abs_err"] = float(torch.maximum((y - y_ref).abs().max(), (h - h_ref).abs().max()))
            if mamba is not None:
                st = a[0].clone()  # mamba's kernel overwrites the state it is given
                # 2.3.2.post1 fails without dt_bias (`*... if dt_bias is not None else 0` unpacks an int): zeros
                kw = {"dt_bias": torch.zeros(D, device="cuda")}
                r["mamba_ms"] = ms(lambda st=st, a=a, kw=kw: mamba(st, *a[1:], **kw), f"mamba step {n, D, S}")
                r["mamba_max_abs_err"] = float((mamba(a[0].clone(), *a[1:], **kw) - y_ref).abs().max())
            result["step_shapes"].append(r)
    report()


if __name__ == "__main__":
    main()
