"""The training loop and command line of the small models beside the world model (state reader, block dynamics).

AdamW with a linear warm-up over the first 5% of the steps, then cosine decay to zero; each step draws
its own minibatch. The world model's trainer (hclsm.training.trainer) has its own schedule and stages.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn


def fit_minibatches(module: nn.Module, n: int, batch: int, loss_of: Callable[[torch.Tensor], torch.Tensor],
                    steps: int, lr: float, seed: int = 0, on_step: Callable | None = None) -> None:
    """Train `module` for `steps` steps: each draws `batch` indices of `n` examples (seeded) and minimises
    loss_of(indices); on_step(step, loss) after each. Leaves the module in eval mode."""
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(module.parameters(), lr, weight_decay=1e-4)
    warm = max(1, steps // 20)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warm) * 0.5 * (1.0 + math.cos(math.pi * s / steps)))
    module.train(True)
    for step in range(steps):
        loss = loss_of(torch.randint(n, (batch,), generator=g))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if on_step:
            on_step(step, loss.item())
    module.train(False)


def fit_parser(description: str, out_example: str, batch: int, lr: float) -> argparse.ArgumentParser:
    """The arguments every such fit takes: --data (one or more datasets with observation.environment_state),
    --val-data, --out, --steps, --batch, --lr, --eval-every, --seed."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--data", required=True, nargs="+", help="datasets with observation.environment_state")
    p.add_argument("--val-data", default=None, help="held-out dataset (default: a tenth of each --data's episodes)")
    p.add_argument("--out", required=True, help=f"file to write (e.g. {out_example})")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=batch)
    p.add_argument("--lr", type=float, default=lr)
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    return p


def fit_record(args: argparse.Namespace, history: list[dict], t0: float, **fields) -> dict:
    """The `fit` record such a fit stores in its file: the data (fit_parser's --data, --val-data), `fields` (what is
    particular to the fit), --steps, --batch, --seed, the held-out errors (the last and the history), wall time since
    t0 and the date."""
    import time

    return {"data": [str(d) for d in args.data], "val_data": str(args.val_data or "10% of each --data's episodes"),
            **fields, "steps": args.steps, "batch": args.batch, "seed": args.seed, "held_out": history[-1],
            "history": history, "wall_s": time.time() - t0, "date": time.strftime("%Y-%m-%d")}


def check_at_least_one(args: argparse.Namespace, *names: str) -> None:
    """SystemExit naming every one of the integer options `names` (argparse dests) that is below 1."""
    bad = [f"--{n.replace('_', '-')} {getattr(args, n)}" for n in names if getattr(args, n) < 1]
    if bad:
        raise SystemExit(f"error: {', '.join(bad)}: must be >= 1")


def train_and_val(args: argparse.Namespace, open_data=None) -> tuple[list, list]:
    """(training datasets, held-out datasets) opened with `open_data` (default PushTClips.open; the dynamics fits
    pass hclsm.data.states.StateEpisodes.open, which decodes no frames): --data and --val-data, or without
    --val-data a tenth of each --data's episodes held out. Raises hclsm.data.clips.DatasetError on a bad dataset."""
    if open_data is None:
        from hclsm.data.clips import PushTClips

        open_data = PushTClips.open
    parts = [open_data(d) for d in args.data]
    if args.val_data:
        return parts, [open_data(args.val_data)]
    splits = [c.split(0.1, seed=0) for c in parts]
    return [t for t, _ in splits], [v for _, v in splits]


def plot_history(path: Path, history: list[dict], curves, title: str, ylabel: str,
                 baseline_label: str = "copy-last") -> None:
    """A PNG of held-out errors along training, log scale: history [{"step": s, key: value, ...}], curves
    [(key, label, matplotlib format, baseline key or None)]; a baseline is drawn dashed at its last value."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    many = len(curves) > 3  # then the legend goes below the axes, not over the curves
    fig, ax = plt.subplots(figsize=(7, 5) if many else (6, 3.5))
    steps = [h["step"] for h in history]
    for key, label, fmt, base in curves:
        ax.plot(steps, [h[key] for h in history], fmt, label=label)
        if base is not None:
            ax.axhline(history[-1][base], ls="--", color=ax.lines[-1].get_color(), label=f"{label}: {baseline_label}")
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.set_yscale("log")
    if many:
        ax.legend(fontsize=7, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.15))
    else:
        ax.legend(fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def evaluated_progress(module: nn.Module, steps: int, eval_every: int, evaluate: Callable[[], dict], desc: str,
                       postfix: Callable[[dict, float], dict]):
    """(on_step for fit_minibatches, history, tqdm bar): history starts with evaluate() at step 0 and gains
    {"step": s, **evaluate()} every eval_every steps and at the last; the bar shows postfix(latest, loss)."""
    from tqdm import tqdm

    history = [{"step": 0, **evaluate()}]
    bar = tqdm(total=steps, desc=desc, unit="step")

    def on_step(step: int, loss: float) -> None:
        bar.update(1)
        if (step + 1) % eval_every == 0 or step + 1 == steps:
            history.append({"step": step + 1, **evaluate()})
            module.train(True)  # evaluate() may have switched it to eval mode
            bar.set_postfix(**postfix(history[-1], loss))

    return on_step, history, bar
