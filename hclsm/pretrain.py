"""Offline two-stage pretraining from any LeRobot PushT dataset.

    python -m hclsm.pretrain --data data/pusht_sim --preset small --steps 20000 --out runs/small
    python -m hclsm.pretrain --resume runs/small [--steps 30000]
    torchrun --nproc-per-node 8 -m hclsm.pretrain --data ... --out ...     # DDP (add --fsdp for FSDP)

Under torchrun, each rank trains on its own slice of the episodes with batch_size / world clips;
only rank 0 logs and writes checkpoints; `--resume` works with any world size.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import torch

from hclsm.config import HCLSMConfig
from hclsm.data.clips import DatasetError, PushTClips
from hclsm.training.checkpoint import CheckpointError, read
from hclsm.training.trainer import Trainer


def parse_overrides(items: list[str]) -> dict:
    """["dec_grid=24", "slot_init_noise=0.3"] -> {"dec_grid": 24, "slot_init_noise": 0.3}, typed by the config field."""
    defaults = HCLSMConfig()
    settable = sorted(f.name for f in dataclasses.fields(HCLSMConfig) if f.name not in ("extra", "preset_name"))
    out = {}
    for item in items:
        name, sep, raw = item.partition("=")
        if not sep or name not in settable:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {settable}")
        kind = type(getattr(defaults, name))
        try:
            if kind is bool:
                if raw.lower() not in ("1", "0", "true", "false"):
                    raise ValueError
                out[name] = raw.lower() in ("1", "true")
            else:
                out[name] = kind(raw)
        except ValueError:
            raise ValueError(f"--set {item!r}: {name} takes a {kind.__name__}, got {raw!r}") from None
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m hclsm.pretrain", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", help="local LeRobot dataset folder, or a hub repo id such as lerobot/pusht")
    p.add_argument("--preset", default="small", choices=HCLSMConfig.preset_names())
    p.add_argument("--steps", type=int, default=None, help="total optimiser steps (default 2000)")
    p.add_argument("--out", help="run directory (checkpoints, logs, figures)")
    p.add_argument("--resume", help="continue the run in this directory exactly where it stopped")
    p.add_argument("--init", metavar="CHECKPOINT",
                   help="fine-tune: start from this checkpoint's weights and config (its preset; --set still applies)")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--clip-len", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--val-every", type=int, default=200)
    p.add_argument("--ckpt-every", type=int, default=500)
    p.add_argument("--compile", action="store_true",
                   help="torch.compile perception, slot attention and decoder (GPU throughput; same checkpoints)")
    p.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=None,
                   help="convolution weights in channels-last layout (default: on CUDA without --fsdp; faster cuDNN "
                        "convolutions)")
    p.add_argument("--fsdp", action="store_true", help="under torchrun: FSDP instead of DDP (larger presets)")
    p.add_argument("--shard", choices=("episodes", "batch"), default="episodes",
                   help="under torchrun: per-rank episode shards, or slices of one shared global batch")
    p.add_argument("--reference-ssm", action="store_true",
                   help="plain PyTorch SSM loop instead of the hclsm.kernels fast path (debugging)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override any HCLSMConfig field, e.g. --set dec_grid=24 --set slot_init_noise=0.3 (repeatable)")
    p.add_argument("--time-budget-s", type=float, help="shrink --steps to what fits in this many seconds")
    p.add_argument("--pause-after-s", type=float, metavar="SECONDS",
                   help="stop after this many seconds with a checkpoint; --resume RUN_DIR continues exactly")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = p.parse_args(argv)
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    if distributed:
        import torch.distributed as dist

        cuda = args.device.startswith("cuda") and torch.cuda.is_available()
        local = int(os.environ.get("LOCAL_RANK", "0"))
        dist.init_process_group("nccl" if cuda else "gloo")
        if cuda:
            torch.cuda.set_device(local)
            args.device = f"cuda:{local}"
    run_kw = dict(shard=args.shard, fsdp=args.fsdp, compile="inductor" if args.compile else None,
                  channels_last=args.channels_last)
    try:
        if args.resume:
            ck = read(f"{args.resume}/last.pt")
            cfg = HCLSMConfig.from_dict(ck["config"])
            data = args.data or json.loads(open(f"{args.resume}/run.json").read())["data"]
            clips = PushTClips.open(data, clip_len=cfg.clip_len)
            tr = Trainer.resume(args.resume, clips, clips, steps=args.steps, device=args.device,
                                val_every=args.val_every, ckpt_every=args.ckpt_every, **run_kw)
        else:
            if not args.data or not args.out:
                p.error("--data and --out are required (or --resume RUN_DIR)")
            over = {k: v for k, v in (("batch_size", args.batch_size), ("clip_len", args.clip_len),
                                      ("lr", args.lr)) if v is not None}
            if args.reference_ssm:
                over["use_reference_ssm"] = True
            over.update(parse_overrides(args.set))
            init = read(args.init) if args.init else None
            cfg = (HCLSMConfig.from_dict(init["config"]).replace(**over) if init
                   else HCLSMConfig.preset(args.preset, **over))
            clips = PushTClips.open(args.data, clip_len=cfg.clip_len)
            train, val = clips.split(args.val_fraction, seed=args.seed)
            tr = Trainer(cfg, train, val, args.out, args.steps or 2000, device=args.device, seed=args.seed,
                         val_every=args.val_every, ckpt_every=args.ckpt_every, time_budget_s=args.time_budget_s,
                         **run_kw)
            if init:
                tr.init_weights(init["model"])
            if tr.rank == 0:
                tr.run_dir.mkdir(parents=True, exist_ok=True)
                (tr.run_dir / "run.json").write_text(json.dumps({"data": str(args.data), "argv": sys.argv[1:]}))
    except (DatasetError, CheckpointError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    res = tr.fit(pause_after_s=args.pause_after_s)
    if distributed:
        dist.destroy_process_group()
    if tr.rank != 0:
        return
    last = res.val_log[-1] if res.val_log else {}
    state = "done" if res.step >= tr.steps else f"paused at step {res.step} of {tr.steps} (--resume {tr.run_dir})"
    print(f"{state}: {res.step} steps in {res.wall_s:.0f}s, non-finite steps {res.nonfinite_steps}, "
          f"val recon {last.get('recon', float('nan')):.5f}, val pred_recon {last.get('pred_recon', float('nan')):.5f}; "
          f"checkpoint {res.run_dir / 'last.pt'}")


if __name__ == "__main__":
    main()
