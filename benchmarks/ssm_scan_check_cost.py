"""The dt check's cost in the scan's forward without gradients (GPU): at each benchmark shape, the loop (the
PyTorch reference) and our forward with check_finite off, on (the kernel raises a flag kept between calls), and on
with a fresh zeroed flag each call (before session 44: one fill kernel launched a call), in turns for --rounds
rounds; median ms of triton.testing.do_bench, and each forward's speed-up on the loop.

    python3 benchmarks/ssm_scan_check_cost.py --rounds 3 --out DIR    # writes DIR/ssm_scan_check_cost.{json,md}
"""

import argparse
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402
from ssm_scan import SHAPES, inputs  # noqa: E402

from hclsm.kernels import ssm_triton  # noqa: E402
from hclsm.kernels.ssm_scan import selective_scan, selective_scan_ref  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3, help="turns of the four timings at each shape (default 3)")
    p.add_argument("--out", default=None, help="folder for ssm_scan_check_cost.{json,md} (default: print only)")
    args = p.parse_args()
    if args.rounds < 1:
        p.error(f"--rounds {args.rounds}: give 1 or more")
    if not torch.cuda.is_available():
        sys.exit("ssm_scan_check_cost.py times CUDA kernels: no GPU here (the CPU path has no Triton launch)")
    from triton.testing import do_bench

    persistent = ssm_triton._dt_flag

    def fresh_flag(device):  # the check before session 44: a zeroed flag allocated and filled every call
        return torch.zeros(1, device=device, dtype=torch.float32)

    rows = []
    with torch.no_grad():
        for shape in SHAPES:
            xs = inputs(*shape)
            t = {"loop": [], "unchecked": [], "checked": [], "checked_fresh_flag": []}
            for _ in range(args.rounds):
                t["loop"].append(do_bench(lambda a=xs: selective_scan_ref(*a)))
                t["unchecked"].append(do_bench(lambda a=xs: selective_scan(*a, check_finite=False)))
                t["checked"].append(do_bench(lambda a=xs: selective_scan(*a, check_finite=True)))
                ssm_triton._dt_flag = fresh_flag
                try:
                    t["checked_fresh_flag"].append(do_bench(lambda a=xs: selective_scan(*a, check_finite=True)))
                finally:
                    ssm_triton._dt_flag = persistent
            rows.append({"shape": list(shape), "ms": t, "median_ms": {k: statistics.median(v) for k, v in t.items()}})
            print(shape, {k: round(v, 4) for k, v in rows[-1]["median_ms"].items()}, flush=True)
    lines = [f"The scan's forward without gradients, ms (median of {args.rounds} do_bench runs each; x the loop):", "",
             "| tracks,T,D,S | loop | check off | check on | check on, fresh flag each call |", "|---|---|---|---|---|"]
    for r in rows:
        m = r["median_ms"]
        cells = [f"{m[k]:.4f} ({m['loop'] / m[k]:.1f}x)" for k in ("unchecked", "checked", "checked_fresh_flag")]
        lines.append(f"| {','.join(map(str, r['shape']))} | {m['loop']:.3f} | " + " | ".join(cells) + " |")
    if args.out:
        write_result("ssm_scan_check_cost", {"rounds": args.rounds, "shapes": rows}, "\n".join(lines), args.out)
    else:
        print("\n".join(lines))


if __name__ == "__main__":
    main()
