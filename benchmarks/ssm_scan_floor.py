"""How fast can the card do the selective scan's arithmetic alone? A kernel with the forward's per-element work and
no memory traffic, timed with the exps on the MUFU units, a share of them as a polynomial on the fp32 units, or none.

    python3 benchmarks/ssm_scan_floor.py [--shape 512,16,512,64] [--out DIR]   # writes DIR/ssm_scan_floor.{json,md}

Issue 6 asks for the forward at (512,16,512,64) in <= 0.045 ms. Each of its tracks x T x D x S element-steps needs
`h = exp(dt A) h + (dt x) B` and `y += C h`: one exp and four fp32 instructions (dt x A, (dt x) x B, two fused
multiply-adds). `_arith` does exactly that on a program's (BLOCK_D, S) state tile, with dt, x, B, C made in
registers from a few values loaded once (a handful of vector ops a step, against the tile's thousands), and stores
one y sum per channel at the end so nothing is optimised away: what it measures is what an H100 needs for the scan's
arithmetic before any load, store or layout change of the real kernel. The state's S columns are split in
four tiles of S / 4, each with its exps computed by `tl.exp2` (MUFU.EX2), by `_poly_exp2` (a degree-4 or 5
polynomial and an exponent shift: ten fp32 / integer instructions, relative error 2.7e-6 / 2.3e-7 in fp32), or not
at all (`none`: the four fp32 instructions alone). Each variant's y is checked against float64 arithmetic on the
same values (`reference`) before it is timed.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch
import triton
import triton.language as tl

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

LOG2E = 1.4426950408889634
MAGIC = 12582912.0  # 1.5 x 2^23: x + MAGIC keeps round(x) in its low mantissa bits, for |x| < 2^22
TARGET_MS = 0.045  # issue 6's forward target at (512,16,512,64)
# a variant = the exp mode of each of the four column tiles: 0 MUFU, 1 polynomial, 2 none
VARIANTS = {"mufu": (0, 0, 0, 0), "poly_1of4": (1, 0, 0, 0), "poly_2of4": (1, 1, 0, 0), "poly_3of4": (1, 1, 1, 0),
            "poly_4of4": (1, 1, 1, 1), "none": (2, 2, 2, 2)}


def poly_coefficients(degree: int) -> list[float]:
    """Coefficients c0..c_degree of a polynomial p(f) ~ 2^f on [-0.5, 0.5], least squares in relative error on
    Chebyshev nodes."""
    f = 0.5 * np.cos(np.pi * (np.arange(2000) + 0.5) / 2000)
    y = 2.0 ** f
    c, *_ = np.linalg.lstsq(np.vander(f, degree + 1, increasing=True) / y[:, None], np.ones_like(f), rcond=None)
    return c.tolist()


@triton.jit
def _poly_exp2(e, c0, c1, c2, c3, c4, c5, DEGREE: tl.constexpr):
    """2^e for e <= 0 on the fp32 units: e = r + f with r = round(e) and |f| <= 1/2, 2^f by Horner, 2^r added to the
    exponent bits."""
    e = tl.maximum(e, -126.0)
    t = e + 12582912.0  # MAGIC
    f = e - (t - 12582912.0)
    if DEGREE == 5:
        p = c5 * f + c4
        p = p * f + c3
    else:
        p = c4 * f + c3
    p = p * f + c2
    p = p * f + c1
    p = p * f + c0
    # t's bits are MAGIC's plus r, and MAGIC's low 9 bits are zero, so shifting them left by 23 gives r << 23
    bits = p.to(tl.int32, bitcast=True) + (t.to(tl.int32, bitcast=True) << 23)
    return bits.to(tl.float32, bitcast=True)


@triton.jit
def _tile_step(h, A2, u, dt, B, C, c0, c1, c2, c3, c4, c5, MODE: tl.constexpr, DEGREE: tl.constexpr):
    """One step of a (BLOCK_D, S/4) state tile -> (h, C h elementwise): the caller sums the four tiles' products
    before one sum over the columns, so a step has one cross-thread reduction, not four."""
    e = dt[:, None] * A2
    if MODE == 0:
        a = tl.exp2(e)
    elif MODE == 1:
        a = _poly_exp2(e, c0, c1, c2, c3, c4, c5, DEGREE)
    else:
        a = e  # no exp: the step's fp32 work alone
    h = a * h + u[:, None] * B[None, :]
    return h, h * C[None, :]


@triton.jit
def _arith(A2_ptr, v_ptr, out_ptr, T, c0, c1, c2, c3, c4, c5, D: tl.constexpr, S: tl.constexpr,
           BLOCK_D: tl.constexpr, M0: tl.constexpr, M1: tl.constexpr, M2: tl.constexpr, M3: tl.constexpr,
           DEGREE: tl.constexpr):
    """Program (track, channel block): T steps of the scan's arithmetic on a (BLOCK_D, S) state in registers. dt, x
    (per channel) and B, C (per state) at step t are v's values plus or minus t / 1000."""
    Q: tl.constexpr = S // 4
    rows = tl.program_id(1) * BLOCK_D + tl.arange(0, BLOCK_D)
    cols = tl.arange(0, Q)
    dt0, x0 = tl.load(v_ptr + rows), tl.load(v_ptr + D + rows)
    A2a = tl.load(A2_ptr + rows[:, None] * S + cols[None, :])
    A2b = tl.load(A2_ptr + rows[:, None] * S + Q + cols[None, :])
    A2c = tl.load(A2_ptr + rows[:, None] * S + 2 * Q + cols[None, :])
    A2d = tl.load(A2_ptr + rows[:, None] * S + 3 * Q + cols[None, :])
    Ba, Bb = tl.load(v_ptr + 2 * D + cols), tl.load(v_ptr + 2 * D + Q + cols)
    Bc, Bd = tl.load(v_ptr + 2 * D + 2 * Q + cols), tl.load(v_ptr + 2 * D + 3 * Q + cols)
    Ca, Cb = tl.load(v_ptr + 2 * D + S + cols), tl.load(v_ptr + 2 * D + S + Q + cols)
    Cc, Cd = tl.load(v_ptr + 2 * D + S + 2 * Q + cols), tl.load(v_ptr + 2 * D + S + 3 * Q + cols)
    ha = tl.zeros((BLOCK_D, Q), tl.float32)
    hb = tl.zeros((BLOCK_D, Q), tl.float32)
    hc = tl.zeros((BLOCK_D, Q), tl.float32)
    hd = tl.zeros((BLOCK_D, Q), tl.float32)
    y = tl.zeros((BLOCK_D,), tl.float32)
    for t in range(T):
        s = t * 0.001
        dt = dt0 + s
        u = dt * (x0 - s)
        ha, ya = _tile_step(ha, A2a, u, dt, Ba + s, Ca - s, c0, c1, c2, c3, c4, c5, M0, DEGREE)
        hb, yb = _tile_step(hb, A2b, u, dt, Bb + s, Cb - s, c0, c1, c2, c3, c4, c5, M1, DEGREE)
        hc, yc = _tile_step(hc, A2c, u, dt, Bc + s, Cc - s, c0, c1, c2, c3, c4, c5, M2, DEGREE)
        hd, yd = _tile_step(hd, A2d, u, dt, Bd + s, Cd - s, c0, c1, c2, c3, c4, c5, M3, DEGREE)
        y += tl.sum(ya + yb + yc + yd, 1)
    tl.store(out_ptr + tl.program_id(0) * D + rows, y)


def inputs(D: int, S: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """A2 (D, S) = A log2(e) with A in [-1.1, -0.1] (the benchmarks' A); v = dt0 (D,), x0 (D,), B0 (S,), C0 (S,)."""
    g = torch.Generator().manual_seed(0)
    A = -torch.rand(D, S, generator=g) - 0.1
    v = torch.cat([torch.rand(D, generator=g) * 0.5 + 0.2, torch.randn(D, generator=g),
                   torch.randn(S, generator=g), torch.randn(S, generator=g)])
    return (A * LOG2E).to(device), v.to(device)


def reference(A2: torch.Tensor, v: torch.Tensor, T: int, modes: tuple[int, ...]) -> torch.Tensor:
    """`_arith`'s y for one track (D,), in float64 (exp2 exact where a tile's mode computes one)."""
    A2, v = A2.double().cpu(), v.double().cpu()
    D, S = A2.shape
    h, y = torch.zeros(D, S, dtype=torch.float64), torch.zeros(D, dtype=torch.float64)
    none = torch.cat([torch.full((S // 4,), m == 2) for m in modes])
    for t in range(T):
        s = t * 0.001
        dt, x, B, C = v[:D] + s, v[D:2 * D] - s, v[2 * D:2 * D + S] + s, v[2 * D + S:] - s
        e = dt[:, None] * A2
        h = torch.where(none, e, torch.exp2(e)) * h + (dt * x)[:, None] * B
        y += h @ C
    return y


def launch(A2, v, out, n, T, modes, coeffs, degree, block_d, warps):
    D, S = A2.shape
    c = (coeffs + [0.0] * 6)[:6]
    _arith[(n, D // block_d)](A2, v, out, T, *c, D=D, S=S, BLOCK_D=block_d, M0=modes[0], M1=modes[1],
                               M2=modes[2], M3=modes[3], DEGREE=degree, num_warps=warps)


def shape_arg(text: str) -> tuple[int, int, int, int]:
    parts = text.split(",")
    if len(parts) != 4 or not all(p.strip().isdigit() and int(p) > 0 for p in parts):
        raise argparse.ArgumentTypeError(f"--shape {text!r}: give tracks,T,D,S as four positive integers")
    n, T, D, S = (int(p) for p in parts)
    if S % 4 or S // 4 & (S // 4 - 1):
        raise argparse.ArgumentTypeError(f"--shape {text!r}: S must be 4 x a power of two (the four column tiles)")
    return n, T, D, S


def build(modes, degree: int, block_d: int, warps: int, shape) -> dict:
    """`_arith`'s sm_90 build for a variant at shape (no GPU needed): benchmarks/ssm_kernel_resources.py's row of
    registers, stack, SASS counts and loop size."""
    from ssm_kernel_resources import compile_kernel

    n, T, D, S = shape
    return compile_kernel(_arith, {"T": T, **{f"c{i}": 0.5 for i in range(6)}},
                          dict(D=D, S=S, BLOCK_D=block_d, M0=modes[0], M1=modes[1], M2=modes[2], M3=modes[3],
                               DEGREE=degree, num_warps=warps))


def issue_floor_ms(modes, degree: int, block_d: int, warps: int, shape) -> tuple[int, float]:
    """(instructions in the loop over T of the variant's sm_90 build, the time 132 multiprocessors at 1.98 GHz need
    to issue them at one warp instruction a clock per scheduler): its floor from its code, stalls not counted."""
    from ssm_kernel_resources import issue_floor_us

    row = build(modes, degree, block_d, warps, shape)
    return row["loop_body"], issue_floor_us(row | {"block_d": block_d}, shape, 132, 1.98, {}) / 1e3


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shape", type=shape_arg, default=(512, 16, 512, 64), help="tracks,T,D,S (default 512,16,512,64)")
    p.add_argument("--block-d", default="32,64,128", help="channels a program, comma-separated (default 32,64,128)")
    p.add_argument("--warps", type=int, default=4, help="warps a program (default 4)")
    p.add_argument("--out", default=None, help="folder for ssm_scan_floor.{json,md} (default: print only)")
    args = p.parse_args()
    n, T, D, S = args.shape
    try:
        blocks = [int(b) for b in args.block_d.split(",")]
    except ValueError:
        p.error(f"--block-d {args.block_d!r}: give channel counts separated by commas, e.g. 32,64")
    bad = [b for b in blocks if b < 1 or D % b or b & (b - 1)]
    if bad:
        p.error(f"--block-d {bad}: each must be a power of two that divides D = {D}")
    device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cpu" and os.environ.get("TRITON_INTERPRET") != "1":
        sys.exit("ssm_scan_floor.py times a CUDA kernel: no GPU here (TRITON_INTERPRET=1 runs its checks on a CPU)")
    A2, v = inputs(D, S, device)
    out = torch.empty(n, D, device=device)
    rows = []
    for block_d in blocks:
        for degree in (5, 4):
            coeffs = poly_coefficients(degree)
            for name, modes in VARIANTS.items():
                if degree == 4 and 1 not in modes:
                    continue  # no polynomial: the same kernel as at degree 5
                out.fill_(float("nan"))
                launch(A2, v, out, n, T, modes, coeffs, degree, block_d, args.warps)
                ref = reference(A2, v, T, modes)
                err = float(((out[0].double().cpu() - ref).abs() / ref.abs().clamp_min(1e-3)).max())
                row = {"variant": name, "degree": degree if 1 in modes else None, "modes": list(modes),
                       "block_d": block_d, "max_rel_err": err, "poly_share": modes.count(1) / 4}
                if device == "cuda":
                    from triton.testing import do_bench

                    row["ms"] = do_bench(lambda m=modes, c=coeffs, d=degree, b=block_d: launch(
                        A2, v, out, n, T, m, c, d, b, args.warps), rep=200)
                    row["loop_instructions"], row["issue_floor_ms"] = issue_floor_ms(modes, degree, block_d,
                                                                                      args.warps, args.shape)
                rows.append(row)
                print(row, flush=True)
    steps = n * T * D * S
    lines = [f"The scan's arithmetic alone at {n},{T},{D},{S} ({steps / 1e6:.0f} M element-steps; no memory traffic "
             f"but a y per channel at the end), {args.warps} warps a program; median ms of triton.testing.do_bench; "
             f"issue floor: the loop's sm_90 instructions issued at one a clock per scheduler (132 SMs, 1.98 GHz); "
             f"issue 6's forward target {TARGET_MS} ms:", "",
             "| exps | polynomial degree | share by polynomial | BLOCK_D | ms | issue floor ms | max rel err |",
             "|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: r.get("ms", 0.0)):
        lines.append(f"| {r['variant']} | {r['degree'] or '-'} | {r['poly_share']:.2f} | {r['block_d']} | "
                     f"{r.get('ms', float('nan')):.4f} | {r.get('issue_floor_ms', float('nan')):.4f} | "
                     f"{r['max_rel_err']:.1e} |")
    result = {"shape": [n, T, D, S], "warps": args.warps, "target_ms": TARGET_MS, "rows": rows}
    if args.out:
        write_result("ssm_scan_floor", result, "\n".join(lines), Path(args.out))
    else:
        print("\n".join(lines))


if __name__ == "__main__":
    main()
