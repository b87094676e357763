"""Which training choices let slots decompose PushT? Train config variants side by side, score each.

    python benchmarks/decomposition_sweep.py --data data/gpu --val-data data/val_sweep --seconds 300 [--steps N] \
        [--variants base,noise,...] [--preset small] [-- EXTRA PRETRAIN ARGS]

Every variant is `python -m hclsm.pretrain` with its own `--set FIELD=VALUE` overrides and the same
wall-clock budget, all started at once (on one GPU they share it; on a CPU give each one thread).
Afterwards each exported model is scored with `hclsm.eval.decomposition` on held-out episodes
(FG-ARI, mBO, alive slots) and its final validation reconstruction; one JSON + markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from common import split_at_dashes, write_result

# name -> config overrides. "base" is the preset; the others change one thing each, "all" combines them.
VARIANTS: dict[str, list[str]] = {
    "base": [],
    "old_decoder": ["dec_rgb=sigmoid", "dec_pos_map=false"],  # the decoder before 2026-12-13
    "fast_lr": ["lr=1e-3", "grad_clip=5.0"],
    "init_noise": ["slot_init_noise=0.5"],
    "grid24": ["dec_grid=24"],
    "exist_stage2": ["existence_from_stage=2"],
    "exist_masks": ["existence_target=masks"],  # the pre-2026-12-14 existence target (config comment)
    "dyn_detach": ["dyn_grad_to_slots=false"],  # stage-2 terms do not train the slots (config)
    "track_prev": ["track_init=previous", "dyn_grad_to_slots=true", "jepa_target=ema"],  # from the last frame's slots
    "track_prev_detach": ["track_init=previous", "dyn_grad_to_slots=false", "jepa_target=ema", "jepa_space=layer_norm",
                          "w_rollout_jepa=0.0"],  # the defaults of 2026-12-14
    "pre_2026_12_14": ["track_init=prediction", "dyn_grad_to_slots=true", "jepa_target=ema", "jepa_space=layer_norm",
                       "w_rollout_jepa=0.0"],  # the shipped model's settings
    # predicted slots compared in raw space (their norm drifted under layer_norm, config jepa_space), and
    # open-loop imagined slots matched to the EMA target as one-step predictions are
    "jepa_raw": ["jepa_space=raw", "w_rollout_jepa=0.0", "jepa_target=ema"],
    "jepa_raw_roll": ["jepa_space=raw", "w_rollout_jepa=1.0", "jepa_target=ema"],
    "jepa_raw_roll_post": ["jepa_space=raw", "w_rollout_jepa=1.0", "jepa_target=posterior"],  # the defaults since 12-15
    "fg3": ["w_foreground=3.0"],  # foreground weight 10 kept the static scene from being learned (CPU probe)
    "fg3_noise_exist2": ["w_foreground=3.0", "slot_init_noise=0.5", "existence_from_stage=2"],
    "fg3_noise": ["w_foreground=3.0", "slot_init_noise=0.5"],
    "fg3_noexist": ["w_foreground=3.0", "w_existence=0.0"],
    "stage1_long": ["stage1_fraction=0.6"],  # CPU tiny: FG-ARI fell 0.318 -> 0.143 as stage 2 went on
    # imagined slots trained like posteriors: heads + EMA-target matching on the open-loop steps, longer rollout
    "imagined": ["w_imagined_heads=1.0", "w_rollout_jepa=1.0", "rollout_steps=6"],
    "vit1": ["vit_depth=1"],  # near-local tokens: one attention layer mixes less of the scene into each token
    "all": ["lr=1e-3", "grad_clip=5.0", "slot_init_noise=0.5", "dec_grid=24", "existence_from_stage=2"],
    "all_vit1": ["lr=1e-3", "grad_clip=5.0", "slot_init_noise=0.5", "dec_grid=24", "existence_from_stage=2",
                 "vit_depth=1"],
}


def main() -> None:
    argv, extra = split_at_dashes(sys.argv[1:])
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="training dataset (LeRobot folder)")
    p.add_argument("--val-data", required=True, help="held-out dataset with environment_state, for FG-ARI")
    p.add_argument("--seconds", type=float, default=300.0, help="wall-clock training budget per variant")
    p.add_argument("--steps", type=int, default=None,
                   help="train every variant this many steps instead (a time budget fits each variant's schedule "
                        "to its own speed, so variants that share a CPU unevenly end at different steps)")
    p.add_argument("--variants", default=",".join(VARIANTS), help=f"comma list from {list(VARIANTS)}")
    p.add_argument("--preset", default="small")
    p.add_argument("--frames", type=int, default=200, help="held-out frames scored per variant")
    p.add_argument("--out", default="runs/sweep", help="run folders and logs")
    p.add_argument("--results", default=None, help="results folder (default benchmarks/results)")
    args = p.parse_args(argv)
    names = [n for n in args.variants.split(",") if n]
    bad = [n for n in names if n not in VARIANTS]
    if bad:
        raise SystemExit(f"error: unknown variants {bad}; choose from {list(VARIANTS)}")
    if args.steps is not None and args.steps < 1:
        raise SystemExit(f"error: --steps must be >= 1, got {args.steps}")
    budget = ["--steps", str(args.steps)] if args.steps else ["--steps", "1000000", "--time-budget-s", str(args.seconds)]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    procs = {}
    t0 = time.time()
    for n in names:
        cmd = [sys.executable, "-m", "hclsm.pretrain", "--data", args.data, "--preset", args.preset,
               *budget, "--out", str(out / n),
               "--val-every", "250", "--ckpt-every", "100000", *[a for s in VARIANTS[n] for a in ("--set", s)], *extra]
        log = open(out / f"{n}.log", "w")
        procs[n] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=os.environ.copy()), cmd)
        print(f"started {n}: {' '.join(cmd[1:])}", flush=True)
    for n, (proc, _) in procs.items():
        proc.wait()
        print(f"{n} finished (exit {proc.returncode}) at {time.time() - t0:.0f}s", flush=True)

    import torch

    from hclsm.data.clips import PushTClips
    from hclsm.eval.decomposition import evaluate
    from hclsm.training.checkpoint import load_model

    torch.set_flush_denormal(True)
    val = PushTClips.open(args.val_data)
    rows = []
    for n, (proc, cmd) in procs.items():
        row = {"variant": n, "overrides": VARIANTS[n], "exit": proc.returncode, "command": " ".join(cmd[1:])}
        model_path = out / n / "model.pt"
        if proc.returncode == 0 and model_path.exists():
            ck = torch.load(model_path, map_location="cpu", weights_only=False)
            last = ck["val_log"][-1] if ck["val_log"] else {}
            row |= {"steps": ck["step"], "val_recon": last.get("recon"), "val_pred_recon": last.get("pred_recon"),
                    "nonfinite": ck["nonfinite"]}
            row |= evaluate(load_model(str(model_path)).float().eval(), val, args.frames)
        rows.append(row)
        print(json.dumps(row), flush=True)

    def f(x, spec):
        return format(x, spec) if isinstance(x, (int, float)) else "-"

    each = f"{args.steps} steps" if args.steps else f"{args.seconds:.0f} s"
    md = [f"Decomposition sweep: preset {args.preset}, {each} per variant (all at once), "
          f"data {args.data}, scored on {args.frames} frames of {args.val_data}",
          "", "| variant | overrides | steps | val recon | FG-ARI | mBO | alive |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['variant']} | {' '.join(r['overrides']) or '(preset)'} | {r.get('steps', 'failed')} | "
                  f"{f(r.get('val_recon'), '.4f')} | {f(r.get('fg_ari'), '.3f')} | {f(r.get('mbo'), '.3f')} | "
                  f"{f(r.get('alive_slots_mean'), '.1f')} of {r.get('n_slots', '-')} |")
    write_result("decomposition_sweep", {"seconds": args.seconds, "steps": args.steps, "preset": args.preset, "data": args.data,
                                         "val_data": args.val_data, "rows": rows}, "\n".join(md),
                 Path(args.results) if args.results else None)


if __name__ == "__main__":
    main()
