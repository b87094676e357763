"""What the SSM scan's Triton kernels cost per thread on a Hopper card, read from their compiled code; no GPU needed.

    python benchmarks/ssm_kernel_resources.py [--shape 512,16,512,64] [--arch 90] [--sweep] [--out DIR]

Triton compiles each kernel of `hclsm.kernels.ssm_triton` for sm_ARCH (its bundled ptxas; no card, no driver) with
the launch options the scan would use at --shape = (tracks, T, D, S) (`fwd_launch`, `bwd_launch`, `update_launch`:
the module's FWD / BWD / CHUNK) and the argument specialisation a launch there gets (pointers and the sizes that
are multiples of 16 marked as such). Per kernel it reports, from `cuobjdump -res-usage` and the SASS:

- registers per thread and stack bytes (a stack frame in a kernel with no calls is spilled registers);
- layout conversions in Triton's GPU IR (each moves a vector through shared memory) and barriers (BAR.SYNC);
- global atomic adds (RED / ATOM) and memory fences (MEMBAR: an atomic add with acq_rel order brings them);
- static instruction counts (the code, not how often it runs): MUFU (exp2, on the multifunction unit), SHFL
  (warp shuffles: reductions), FP32 arithmetic (FFMA / FMUL / FADD), global loads / stores, local (spill) traffic;
- the instructions in the body of its outermost loop (the longest backward branch of the SASS: the loop over T, or in a
  backward of several tracks a program the loop over tracks, which holds the loop over T once; the backward's loop over
  T holds its recompute loop once, which runs CHUNK - 1 times every CHUNK steps), the longest loop nested in it, and the
  issue floor: body x trips x the launch's warps / (4 schedulers x --sms x --ghz), the time the warp schedulers need to
  issue the loop at one instruction per clock each, stalls not counted (for a kernel without a loop: all of its
  instructions once). Against a measured time it says whether a kernel is short of issue slots or stalled
  (benchmarks/ssm_scan.py times them on a GPU).

Why: GPU time is scarce here, and registers, spills and barriers explain much of a kernel's speed before it runs.
--sweep adds the channel-block x warp options of benchmarks/ssm_scan.py's launch sweeps. Writes
ssm_kernel_resources.{json,md} under --out (default benchmarks/results).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import triton
from triton.backends.compiler import GPUTarget
from triton.compiler import ASTSource
from triton.experimental.gluon._runtime import GluonASTSource

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402
from ssm_scan import shape_arg  # noqa: E402

from hclsm.kernels import ssm_triton  # noqa: E402

TOOLS = Path(triton.__file__).parent / "backends" / "nvidia" / "bin"
SASS_CLASSES = {"MUFU": r"MUFU\.", "SHFL": r"SHFL\.", "FP32 arith": r"\b(FFMA|FMUL|FADD)\b", "LDG": r"\bLDG\.",
                "STG": r"\bSTG\.", "LDL/STL (spills)": r"\b(LDL|STL)\b", "BAR.SYNC": r"\bBAR\.SYNC",
                "RED/ATOM (global atomics)": r"\b(REDG?|ATOMG?)\.", "MEMBAR": r"\bMEMBAR\b"}


def loops(sass: str) -> list[tuple[int, int]]:
    """(first, last) instruction index of every loop of a SASS listing (the span of each backward branch), longest
    first."""
    spans = []
    for m in re.finditer(r"/\*([0-9a-f]{4,})\*/\s+(?:@!?U?P\w+\s+)?BRA(?:\.\w+)*\s+(?:`\(\.L_x_\d+\)|0x([0-9a-f]+))", sass):
        if m.group(2) is not None and int(m.group(2), 16) < int(m.group(1), 16):
            spans.append((int(m.group(2), 16) // 16, int(m.group(1), 16) // 16))  # sm_90 instructions are 16 bytes
    return sorted(spans, key=lambda s: s[0] - s[1])


def loop_body(sass: str) -> int:
    """Instructions in the outermost loop of a SASS listing: the span of its longest backward branch (0: no loop)."""
    spans = loops(sass)
    return spans[0][1] - spans[0][0] + 1 if spans else 0


def inner_loop_body(sass: str) -> int:
    """Instructions in the longest loop nested inside the outermost one (0: none)."""
    spans = loops(sass)
    inner = [b - a + 1 for a, b in spans[1:] if spans[0][0] <= a and b <= spans[0][1]]
    return max(inner, default=0)


def compile_kernel(fn, sizes: dict[str, int], launch: dict, arch: int = 90) -> dict:
    """Compile the @triton.jit `fn` for sm_`arch` with constexprs + num_warps `launch`; sizes: its integer
    arguments (their values decide the multiple-of-16 specialisation a launch would get) and float ones (a Python
    float: an fp32 scalar). Every other non-constexpr argument is a float32 pointer. -> registers, stack, conversions
    and SASS instruction counts."""
    launch = dict(launch)
    warps = launch.pop("num_warps", 4)
    names = [p.name for p in fn.params if not p.is_constexpr]
    missing = [n for n in names if not n.endswith("_ptr") and n not in sizes]
    if missing:
        raise ValueError(f"{fn.__name__} takes integer arguments {missing}: give them in sizes")
    sig = {n: "*fp32" if n.endswith("_ptr") else "fp32" if isinstance(sizes[n], float) else "i32" for n in names}
    for n in names:  # a launch passes an integer argument equal to 1 as a constant (Triton's specialisation)
        if sig[n] == "i32" and sizes[n] == 1:
            sig[n], launch[n] = "constexpr", 1
    div16 = [n for n in names if sig[n] == "*fp32" or sig[n] == "i32" and sizes[n] % 16 == 0]
    attrs = {(fn.arg_names.index(n),): [["tt.divisibility", 16]] for n in div16}
    source = GluonASTSource if getattr(fn, "is_gluon", lambda: False)() else ASTSource  # ssm_gluon's kernels
    k = triton.compile(source(fn=fn, signature=sig, constexprs=launch, attrs=attrs),
                       target=GPUTarget("cuda", arch, 32), options={"num_warps": warps})
    with tempfile.TemporaryDirectory() as tmp:
        cubin = os.path.join(tmp, "k.cubin")
        Path(cubin).write_bytes(k.asm["cubin"])
        res = subprocess.run([str(TOOLS / "cuobjdump"), "-res-usage", cubin], capture_output=True, text=True,
                             check=True).stdout
        sass = subprocess.run([str(TOOLS / "cuobjdump"), "-sass", cubin], capture_output=True, text=True,
                              check=True).stdout
    m = re.search(r"REG:(\d+) STACK:(\d+) SHARED:(\d+)", res)
    if m is None:
        raise RuntimeError(f"cuobjdump -res-usage gave no REG/STACK line for {fn.__name__}: {res[-300:]}")
    return {"num_warps": warps, "registers": int(m.group(1)), "stack_bytes": int(m.group(2)),
            "shared_bytes": int(m.group(3)), "layout_conversions": k.asm["ttgir"].count("ttg.convert_layout"),
            **{c: len(re.findall(p, sass)) for c, p in SASS_CLASSES.items()}, "loop_body": loop_body(sass),
            "inner_loop_body": inner_loop_body(sass),
            "instructions": len(re.findall(r"/\*[0-9a-f]{4,}\*/\s+\S", sass))}


def issue_floor_us(row: dict, shape, sms: int, ghz: float, launch: dict) -> float:
    """The issue floor of a kernel at shape (see the module docstring), in microseconds: its loop's body times the
    loop's trips (T steps), or, for a kernel without a loop (the one-step
    update), all of its code once, for every warp of the launch. A backward of several tracks a program (TRACKS) has
    its loop over tracks outermost, holding the loop over T once: that body x T trips x every track's warps counts
    the same issue slots, give or take each track's set-up."""
    n, T, D, _ = shape
    warps = n * triton.cdiv(D, row["block_d"]) * row["num_warps"]
    if not row["loop_body"]:
        return row["instructions"] * warps / (4 * sms * ghz * 1e3)
    return row["loop_body"] * T * warps / (4 * sms * ghz * 1e3)


def configs(shape, sweep: bool, sms: int = 132) -> list[tuple[str, object, dict, dict]]:
    """(name, kernel, integer sizes, launch) for the scan's kernels at `shape`: the forward without gradients (the
    inference path), the training forward (chunk starts stored), the backward and the one-step update, as the module
    would launch them on a card of `sms` multiprocessors (the backward's tracks a program depend on it), then each of
    the three from the other kernel set (ssm_gluon's where the default is ssm_triton's, and the other way round); with
    sweep, also ssm_triton's channel-block x warp options."""
    n, T, D, S = shape
    chunk = ssm_triton.training_chunk(T)  # fp32 inputs: 4 where the Gluon backward walks cached, else CHUNK
    nck = max(1, triton.cdiv(T, chunk) - 1)  # chunk starts stored: all but the first
    fsize = {"T": T, "Dm": D, "S": S, "NCK": 1}

    def kernels(gluon: tuple[bool, bool, bool]) -> list:
        """The forward without gradients, the training forward and the backward, each ssm_gluon's (gluon[i]) or
        ssm_triton's, named with its kind."""
        saved = dict(ssm_triton.FWD), dict(ssm_triton.BWD)
        ssm_triton.FWD.update(gluon=gluon[0], gluon_training=gluon[1])
        ssm_triton.BWD["gluon"] = gluon[2]
        try:
            _, inf = ssm_triton.fwd_launch(D, S, None, True, False, False)
            _, train = ssm_triton.fwd_launch(D, S, chunk, True, False, False)
            _, bwd = ssm_triton.bwd_launch(D, S, chunk, True, False, False, n, sms, T=T)
            fk, tk, bk = ssm_triton.fwd_kernel(None), ssm_triton.fwd_kernel(chunk), ssm_triton.bwd_kernel()
        finally:
            ssm_triton.FWD.update(saved[0])
            ssm_triton.BWD.update(saved[1])
        kind = ["(Gluon)" if g else "(Triton)" for g in gluon]
        return [(f"forward {kind[0]}, no gradient", fk, fsize, inf),
                (f"forward {kind[1]}, training (CHUNK {chunk})", tk, fsize | {"NCK": nck}, train),
                (f"backward {kind[2]} (CHUNK {chunk})", bk, fsize | {"NCK": nck}, bwd)]

    defaults = (ssm_triton.FWD["gluon"], ssm_triton.FWD["gluon_training"], ssm_triton.BWD["gluon"])
    _, upd = ssm_triton.update_launch(D, S, True)
    out = kernels(defaults)
    out.append(("one-step update", ssm_triton._update, {"Dm": D, "S": S}, upd))
    out += kernels(tuple(not g for g in defaults))  # the other kernel of each, beside the defaults
    if sweep:
        _, (_, _, _, train), (_, _, _, bwd) = kernels((False, False, False))  # ssm_triton's launches, swept
        for bd in (16, 32, 64):
            for w in (2, 4, 8):
                out.append((f"sweep: forward, training, block_d {bd}, {w} warps", ssm_triton._fwd,
                            fsize | {"NCK": nck}, train | {"BLOCK_D": bd, "num_warps": w}))
                out.append((f"sweep: backward, block_d {bd}, {w} warps", ssm_triton._bwd, fsize | {"NCK": nck},
                            bwd | {"BLOCK_D": bd, "num_warps": w}))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shape", type=shape_arg, default=(512, 16, 512, 64), help="TRACKS,T,D,S (default 512,16,512,64)")
    p.add_argument("--arch", type=int, default=90, help="compute capability x 10 (default 90: H100 / H200)")
    p.add_argument("--sweep", action="store_true", help="also the block_d x warp options of the launch sweeps")
    p.add_argument("--sms", type=int, default=132, help="multiprocessors, for the issue floor (default 132: H100 SXM, H200)")
    p.add_argument("--ghz", type=float, default=1.98, help="SM clock in GHz, for the issue floor (default 1.98: their boost)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    rows = []
    for name, fn, sizes, launch in configs(args.shape, args.sweep, args.sms):
        r = compile_kernel(fn, sizes, launch, args.arch)
        row = {"kernel": name, "block_d": launch["BLOCK_D"], **r}
        row["issue_floor_us"] = round(issue_floor_us(row, args.shape, args.sms, args.ghz, launch), 1)
        rows.append(row)
        print(f"{name}: {r['registers']} registers, {r['stack_bytes']} B stack, issue floor {row['issue_floor_us']} us",
              flush=True)
    cols = ["block_d", "num_warps", "registers", "stack_bytes", "layout_conversions", *SASS_CLASSES, "loop_body",
            "inner_loop_body", "instructions", "issue_floor_us"]
    md = [f"SSM scan kernels compiled for sm_{args.arch} at (tracks, T, D, S) = {args.shape} "
          f"(`python benchmarks/ssm_kernel_resources.py`; static counts of the compiled code; issue floor at "
          f"{args.sms} SMs x {args.ghz} GHz)", "",
          "| kernel | " + " | ".join(c.replace("_", " ") for c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    md += ["| " + " | ".join([r["kernel"]] + ["-" if r[c] is None else str(r[c]) for c in cols]) + " |" for r in rows]
    write_result("ssm_kernel_resources", {"shape": list(args.shape), "arch": args.arch, "sms": args.sms, "ghz": args.ghz,
                                          "rows": rows}, "\n".join(md),
                 Path(args.out) if args.out else None)


if __name__ == "__main__":
    main()
