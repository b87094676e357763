"""Selective-scan speed on one GPU: sequential loop, its torch.compile, our Triton kernel, the memory floor.

    python benchmarks/ssm_scan.py [--no-compile] [--out benchmarks/results]

In one run on one card: device copy bandwidth; then for (tracks, T, D, S) in SHAPES, forward and
forward+backward times (triton.testing.do_bench, median ms) of `selective_scan_ref` (the loop),
`torch.compile(selective_scan_ref)`, and `selective_scan` (Triton on CUDA); the floor is the bytes
the forward must move (read x, dt, B, C, A, D; write y; fp32) divided by the measured bandwidth.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from hclsm.kernels.ssm_scan import selective_scan, selective_scan_ref  # noqa: E402

SHAPES = [(128, 16, 256, 32), (512, 16, 512, 64), (512, 64, 512, 64), (4096, 16, 512, 64)]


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


def main() -> None:
    from triton.testing import do_bench

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--no-compile", action="store_true")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("benchmarks/ssm_scan.py measures GPU kernels: run it on a CUDA machine")
    bw = bandwidth()
    compiled = None if args.no_compile else torch.compile(selective_scan_ref)
    rows, result = [], {"copy_bandwidth_TBps": bw / 1e12, "shapes": []}
    for n, T, D, S in SHAPES:
        floor = (4 * (2 * n * T * D + 2 * n * T * S + D * S + D) + 4 * n * T * D) / bw * 1e3
        r = {"shape": [n, T, D, S], "floor_ms": floor}
        fns = {"loop": selective_scan_ref, "ours": selective_scan}
        if compiled is not None:
            fns["compiled"] = compiled
        for name, fn in fns.items():
            xs = inputs(n, T, D, S)
            r[f"{name}_fwd_ms"] = do_bench(lambda f=fn, a=xs: f(*a))
            xg = inputs(n, T, D, S, grad=True)
            r[f"{name}_fwdbwd_ms"] = do_bench(lambda f=fn, a=xg: f(*a).sum().backward())
        result["shapes"].append(r)
        comp = f"{r['compiled_fwd_ms']:.3f}" if compiled is not None else "-"
        rows.append(f"| {n},{T},{D},{S} | {r['floor_ms']:.4f} | {r['loop_fwd_ms']:.3f} | {comp} | {r['ours_fwd_ms']:.4f} "
                    f"({r['loop_fwd_ms'] / r['ours_fwd_ms']:.0f}x loop, {r['ours_fwd_ms'] / floor:.1f}x floor) | "
                    f"{r['loop_fwdbwd_ms']:.3f} | {r['ours_fwdbwd_ms']:.3f} "
                    f"({r['loop_fwdbwd_ms'] / r['ours_fwdbwd_ms']:.0f}x) |")
    md = "\n".join([f"copy bandwidth {bw / 1e12:.2f} TB/s\n",
                    "| tracks,T,D,S | floor ms | loop fwd | compiled fwd | ours fwd | loop fwd+bwd | ours fwd+bwd |",
                    "|---|---|---|---|---|---|---|", *rows])
    write_result("ssm_scan", result, md, args.out)


if __name__ == "__main__":
    main()
