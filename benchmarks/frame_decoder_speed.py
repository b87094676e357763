"""How long one frame takes in the dream env's frame decoder alone: slots (1, N, d) -> one 96 x 96 image.

    OMP_NUM_THREADS=1 python benchmarks/frame_decoder_speed.py [--files A.pt B.pt] [--bf16] [--rounds 10] [--out DIR]

Each file (default: the shipped checkpoints/frame_decoder.pt) is loaded and compiled (torch.compile, as the dream
env's `compile=True` does; `--no-compile`: eager), then the decoders take turns for --rounds rounds of --calls
calls each at batch 1 on random slots, and each reports the median of its rounds in ms per call: this machine's
speed drifts by up to 2x within minutes, which one pass each would mistake for a difference between decoders.
`--bf16` also times each decoder with bfloat16 weights and inputs, and reports how far its images are from the
fp32 ones (in uint8 steps) on the same slots.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from hclsm.world_model.decoder import to_uint8  # noqa: E402
from hclsm.world_model.frame_decoder import DEFAULT_FRAME_DECODER, load_frame_decoder  # noqa: E402


def ms_per_call(fn, args: tuple, calls: int) -> float:
    t0 = time.perf_counter()
    for _ in range(calls):
        fn(*args)
    return (time.perf_counter() - t0) / calls * 1e3


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--files", nargs="+", default=[str(DEFAULT_FRAME_DECODER)], metavar="FILE",
                   help="frame decoder files (fit_frame_decoder's output); default: the shipped one")
    p.add_argument("--bf16", action="store_true", help="also time each with bfloat16 weights and inputs")
    p.add_argument("--no-compile", dest="compile", action="store_false", help="time the eager decoders")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--calls", type=int, default=200, help="calls per round (default 200)")
    p.add_argument("--slots", type=int, default=6, help="slots per frame (default 6: the small preset's)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if min(args.rounds, args.calls, args.slots) < 1:
        p.error(f"--rounds, --calls and --slots must be >= 1, got {args.rounds}, {args.calls}, {args.slots}")
    if missing := [f for f in args.files if not Path(f).is_file()]:
        p.error(f"--files: no such file {missing[0]} (fit one with `python -m hclsm.training.fit_frame_decoder`)")
    torch.manual_seed(0)
    runs = {}  # name -> (function, its inputs)
    for f in args.files:
        dec = load_frame_decoder(f)
        slots, alive = torch.randn(1, args.slots, dec.cfg.d_slot), torch.ones(1, args.slots)
        variants = [("fp32", dec, torch.float32)] + ([("bf16", copy.deepcopy(dec).to(torch.bfloat16),
                                                       torch.bfloat16)] if args.bf16 else [])
        for kind, m, dtype in variants:
            fn = torch.compile(m, dynamic=False) if args.compile else m
            runs[f"{f} {kind}"] = (fn, (slots.to(dtype), alive.to(dtype)))
    rounds = {k: [] for k in runs}
    bf16_err = {}
    with torch.no_grad():
        for fn, x in runs.values():  # compile, and warm up
            for _ in range(10):
                fn(*x)
        for _ in range(args.rounds):
            for k, (fn, x) in runs.items():
                rounds[k].append(ms_per_call(fn, x, args.calls))
        for f in args.files if args.bf16 else []:
            (a, xa), (b, xb) = runs[f"{f} fp32"], runs[f"{f} bf16"]
            bf16_err[f] = float((to_uint8(a(*xa)).int() - to_uint8(b(*xb).float()).int()).abs().max())
    median = {k: float(np.median(v)) for k, v in rounds.items()}
    res = {"compiled": args.compile, "threads": torch.get_num_threads(), "calls_per_round": args.calls,
           "slots": args.slots, "median_ms": median, "rounds_ms": rounds, "bf16_max_uint8_diff": bf16_err}
    md = "\n".join([f"| frame decoder ({'compiled' if args.compile else 'eager'}, batch 1, {args.slots} slots, "
                    f"{torch.get_num_threads()} torch threads; median of {args.rounds} rounds) | ms per frame |",
                    "|---|---|", *[f"| `{k}` | {v:.3f} |" for k, v in median.items()],
                    *[f"| `{f}` bf16 against fp32 | at most {e:.0f} uint8 steps apart |" for f, e in bf16_err.items()]])
    write_result(f"frame_decoder_speed_cpu{'' if args.compile else '_eager'}", res, md, args.out)
    return res


if __name__ == "__main__":
    main()
