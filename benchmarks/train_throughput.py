"""Training throughput (frames/s = steps x batch x clip_len / s) of a preset on synthetic clips.

    python benchmarks/train_throughput.py --preset small [--steps 30] [--batch-size B] [--compile]
        [--channels-last] [--profile TABLE.txt] [--device cuda]

Synthetic uint8 clips isolate the model + optimiser from data loading (measured separately in
benchmarks/data_throughput.py). Stage-2 steps (all losses), bf16 autocast on CUDA, each with the trainer's
EMA update. --compile: `HCLSM.compile_pixels` (`pretrain --compile`); the warm-up steps
absorb its compile time. --channels-last: the convolution weights in channels-last layout, which cuDNN's
convolutions then keep (an eager batch-32 profile on an H100, 2026-12-22, spent 16% of its device time in
cuDNN's NCHW <-> NHWC conversions). --profile: torch.profiler's op table of 3 more steps, by device time.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from hclsm.config import HCLSMConfig  # noqa: E402
from hclsm.training.trainer import ema_update  # noqa: E402
from hclsm.world_model.model import HCLSM  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="small")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--compile", action="store_true", help="HCLSM.compile_pixels, as `pretrain --compile`")
    p.add_argument("--channels-last", action="store_true", help="convolution weights in channels-last layout")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps first (compiling, autotuning)")
    p.add_argument("--profile", metavar="TXT", help="write torch.profiler's op table of 3 steps here")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    cfg = HCLSMConfig.preset(args.preset, **({"batch_size": args.batch_size} if args.batch_size else {}))
    dev = torch.device(args.device)
    model = HCLSM(cfg).to(dev)
    if args.channels_last:
        model = model.to(memory_format=torch.channels_last)
    target = copy.deepcopy(model).requires_grad_(False)
    if args.compile:
        model.compile_pixels()
        target.compile_pixels()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    B, T = cfg.batch_size, cfg.clip_len
    g = torch.Generator(device=dev).manual_seed(0)
    batch = {"frames": torch.randint(0, 256, (B, T, 3, 96, 96), dtype=torch.uint8, device=dev, generator=g),
             "actions": torch.rand(B, T, 2, device=dev, generator=g) * 2 - 1,
             "mask": torch.ones(B, T, dtype=torch.bool, device=dev), "reward": torch.rand(B, T, device=dev, generator=g),
             "agent_pos": torch.rand(B, T, 2, device=dev, generator=g) * 2 - 1,
             "env_state": torch.rand(B, T, 10, device=dev, generator=g, dtype=torch.float64) * 300}

    def step():
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=dev.type == "cuda"):
            loss = model(batch, target, 2)["total"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        ema_update(target, model, cfg.ema)

    for _ in range(args.warmup):
        step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(args.steps):
        step()
    if dev.type == "cuda":
        torch.cuda.synchronize()
    dt = time.perf_counter() - t0
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
        with profile(activities=acts) as prof:
            for _ in range(3):
                step()
            if dev.type == "cuda":
                torch.cuda.synchronize()
        key = "self_cuda_time_total" if dev.type == "cuda" else "self_cpu_time_total"
        Path(args.profile).parent.mkdir(parents=True, exist_ok=True)
        Path(args.profile).write_text(prof.key_averages().table(sort_by=key, row_limit=60)
                                      + "\n\nby CPU time:\n"
                                      + prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=30))
    fps = args.steps * B * T / dt
    params = sum(q.numel() for q in model.parameters())
    res = {"preset": args.preset, "batch_size": B, "clip_len": T, "compile": args.compile,
           "channels_last": args.channels_last, "steps_per_s": args.steps / dt, "frames_per_s": fps, "params": params}
    md = (f"| preset | params | batch x T | compiled | steps/s | training frames/s |\n|---|---|---|---|---|---|\n"
          f"| {args.preset} | {params / 1e6:.2f}M | {B} x {T} | {'yes' if args.compile else 'no'} "
          f"| {args.steps / dt:.2f} | {fps:.0f} |")
    name = (f"train_throughput_{args.preset}_{dev.type}_b{B}" + ("_compiled" if args.compile else "")
            + ("_channels_last" if args.channels_last else ""))
    write_result(name, res, md, args.out)


if __name__ == "__main__":
    main()
