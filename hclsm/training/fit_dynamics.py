"""Refit a trained model's slot dynamics on long open-loop rollouts from frozen posteriors.

    python -m hclsm.training.fit_dynamics --checkpoint checkpoints/hclsm_default.pt --data DIR --out runs/dyn.pt
    (also writes runs/dyn.png: held-out errors against the horizon, before and after)

Pretraining samples 8-frame clips, so its open-loop term never imagines more than `rollout_steps` (6) steps,
while the 25-step prediction probe (`hclsm.eval.prediction`) and the planners imagine 25. Here everything but
`model.dynamics` stays frozen. Each sample is a real `context`-frame history observed the way `observe` does it,
then `horizon` steps imagined the way `imagine` does under the recorded actions. The loss at every imagined step
is the slot error against the posterior of the true frame (slots matched one to one, in `cfg.jepa_space`, as
pretraining's prediction term), plus, through the frozen heads, the block pose and agent position of the
simulator at that step (`--w-heads`): the dynamics must carry what the heads and the probe read. The result is
a copy of the checkpoint with new dynamics weights and a `dynamics_fit` record of what was done.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hclsm.training.checkpoint import save_atomic, slot_space_fingerprint
from hclsm.training.fit_heads import (
    open_refit,
    pick_windows,
    pose_errors,
    refit_parser,
    save_refit,
    window_batches,
)
from hclsm.world_model.losses import gather_slots, match_slots, pose_target, slot_prediction_error


@torch.no_grad()
def collect(model, clips, starts: int, context: int, horizon: int, seed: int, batch: int = 16) -> dict:
    """`starts` random (episode, start) windows of context + horizon frames, encoded once by the frozen model:
    slots (M, L, N, d) and alive (M, L, N) posteriors (each window tracked from its own first frame, as `observe`
    tracks a context), actions (M, L - 1, 2) normalised, and the simulator's pose (M, L, 4) and agent (M, L, 2)
    targets; L = context + horizon; window (M, 2): each window's (episode, first frame)."""
    dev = next(model.parameters()).device
    span = context + horizon
    picks = pick_windows(clips, span, starts, seed)
    out = {k: [] for k in ("slots", "alive", "actions", "pose", "agent")}
    out["window"] = [torch.tensor(picks, dtype=torch.long)]
    for eps, f, a in tqdm(window_batches(model, clips, picks, span, span, batch), total=-(-len(picks) // batch),
                          desc="encoding windows", leave=False):
        enc = model.encode_sequence(model._frames(f.to(dev)), a.to(dev), need_state=False)
        env = torch.from_numpy(np.stack([ep["env_state"][s:s + span] for ep, s in eps]))
        out["slots"].append(enc["slots"].float().cpu())
        out["alive"].append(torch.sigmoid(enc["alive_logits"].float()).cpu())
        out["actions"].append(a)
        out["pose"].append(pose_target(env))
        out["agent"].append(model.normalizer.normalize(env[..., 6:8].double()).float())
    return {k: torch.cat(v) for k, v in out.items()}


def rollout(model, win: dict, context: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Observe the first `context` posteriors of a batch of windows, imagine the rest under the recorded
    actions -> imagined slots (b, H, N, d) and alive (b, H, N), with gradients into the dynamics.
    The same computation as `observe` (its dynamics pass over the context) followed by `imagine`."""
    slots, alive, acts = win["slots"], win["alive"], win["actions"]
    dyn = model.dynamics.initial_state(slots.shape[0], slots.device)
    for t in range(context - 1):
        _, dyn, _, _ = model.dynamics.step(slots[:, t], alive[:, t], acts[:, t], dyn, check_finite=False)
    z, p = slots[:, context - 1], alive[:, context - 1]
    zs, ps = [], []
    for t in range(context - 1, acts.shape[1]):
        z, dyn, _, _ = model.dynamics.step(z, p, acts[:, t], dyn, check_finite=False)
        p = model.alive_probs(z)
        zs.append(z)
        ps.append(p)
    return torch.stack(zs, 1), torch.stack(ps, 1)


def feature_scale(model, data: dict) -> torch.Tensor:
    """(2d,) spread of the posteriors' slot summary (`model._features`: what the heads and the prediction probe
    read) over the training windows, floored as the probe floors it, so that no near-constant feature dominates."""
    with torch.no_grad():
        f = model._features(data["slots"].flatten(0, 1), data["alive"].flatten(0, 1)).float()
    sd = f.std(0)
    return torch.maximum(sd, 0.05 * sd.mean() + 1e-8)


def imagined(model, win: dict, context: int) -> tuple[torch.Tensor, torch.Tensor]:
    """`rollout` of a batch of windows -> (slot error (b, H) against the true frames' posteriors, slots matched one to
    one, in `cfg.jepa_space`; the imagined states' slot summary (b, H, 2d), what the heads read)."""
    z, p = rollout(model, win, context)
    tgt = win["slots"][:, context:]
    slot_err = slot_prediction_error(z, gather_slots(tgt, match_slots(z, tgt)), model.cfg.jepa_space)
    return slot_err, model._features(z, p)


def losses(model, win: dict, context: int, scale: torch.Tensor | None = None) -> dict:
    """Per-horizon (H,) losses of one batch: `slots` (matched slot error against the true frames' posteriors),
    `heads` (pose + agent squared error of the frozen heads on the imagined states) and, given `scale`
    (`feature_scale`), `features`: the imagined states' slot summary against the posteriors', per feature in
    units of its spread (a linear readout fit on posteriors reads imagined states as well as they match here)."""
    slot_err, f = imagined(model, win, context)
    head_err = ((model.pose_head(f).float() - win["pose"][:, context:]) ** 2).mean(-1) \
        + ((model.agent_head(f).float() - win["agent"][:, context:]) ** 2).mean(-1)
    out = {"slots": slot_err.mean(0), "heads": head_err.mean(0)}
    if scale is not None:
        f_post = model._features(win["slots"][:, context:], win["alive"][:, context:]).float()
        out["features"] = (((f.float() - f_post) / scale) ** 2).mean((0, 2))
    return out


@torch.no_grad()
def errors(model, data: dict, context: int, batch: int = 64) -> dict:
    """Per-horizon means over all windows: slot error, block position (px) and angle (deg) and agent position
    (px) as the frozen heads read them from the imagined states; block_copy_px: copy-last's block error (the true
    pose at the last context frame held)."""
    sums: dict[str, list] = {k: [] for k in ("slot_err", "block_px", "angle_deg", "agent_px", "block_copy_px")}
    n = data["slots"].shape[0]
    for i in range(0, n, batch):
        win = {k: v[i:i + batch] for k, v in data.items()}
        slot_err, f = imagined(model, win, context)
        sums["slot_err"].append(slot_err)
        true = win["pose"][:, context:]
        pos, ang = pose_errors(model.pose_head(f).float(), true)
        sums["block_px"].append(pos)
        sums["block_copy_px"].append(pose_errors(win["pose"][:, context - 1:context].expand_as(true), true)[0])
        sums["angle_deg"].append(ang)
        un = model.normalizer.unnormalize
        sums["agent_px"].append((un(model.agent_head(f).float()) - un(win["agent"][:, context:])).norm(dim=-1))
    return {k: torch.cat(v).mean(0).tolist() for k, v in sums.items()}


def fit(model, data: dict, context: int, steps: int, batch: int, lr: float, w_heads: float, w_features: float = 0.0,
        seed: int = 0, log_every: int = 25, time_budget_s: float | None = None) -> list[dict]:
    """AdamW on `model.dynamics` only, cosine decay, gradient norm clipped at 1; every horizon weighted alike.
    With `time_budget_s`, the pace of steps 5-24 fixes the number of steps (at most `steps`) that fit in the
    budget, and the cosine decays over those: a lease-sized run ends with a finished schedule, not a cut one.
    Returns the logged (step, slots, heads[, features]) losses."""
    torch.manual_seed(seed)
    scale = feature_scale(model, data) if w_features > 0 else None
    params = list(model.dynamics.parameters())
    for q in params:
        q.requires_grad_(True)
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    total = [steps]  # read by the schedule, so a time budget can shorten it once the pace is known
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda t: 0.5 * (1 + math.cos(math.pi * min(t, total[0]) / total[0])))
    g = torch.Generator().manual_seed(seed)
    n, log = data["slots"].shape[0], []
    bar = tqdm(range(steps), desc="fitting dynamics")
    t_start = 0.0
    for step in bar:
        if step >= total[0]:
            break
        if step == 5:  # the pace is taken over steps 5-24: the first few also warm up allocators and kernels
            t_start = time.perf_counter()
        if time_budget_s is not None and step == 25:
            pace = (time.perf_counter() - t_start) / 20
            total[0] = max(26, min(steps, int(time_budget_s / pace)))
            bar.reset(total=total[0])
            bar.update(step)
            print(f"{pace * 1e3:.0f} ms a step: {total[0]} steps fit the {time_budget_s:.0f} s budget")
        i = torch.randint(n, (batch,), generator=g)
        ls = losses(model, {k: v[i] for k, v in data.items()}, context, scale)
        loss = ls["slots"].mean() + w_heads * ls["heads"].mean()
        if scale is not None:
            loss = loss + w_features * ls["features"].mean()
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite loss at step {step}: {loss.item()}; lower --lr")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        if step % log_every == 0 or step == total[0] - 1:
            sl, hd = ls["slots"].detach(), ls["heads"].detach()
            row = {"step": step, "slots": float(sl.mean()), "heads": float(hd.mean()), "slots_last": float(sl[-1]),
                   "heads_last": float(hd[-1])}
            if scale is not None:
                row["features"] = float(ls["features"].detach().mean())
            log.append(row)
            bar.set_postfix(slots=f"{row['slots']:.3f}", heads=f"{row['heads']:.4f}")
    for q in params:
        q.requires_grad_(False)
    return log


def plot_horizons(path, before: dict, after: dict) -> None:
    """A PNG of the held-out errors (`errors`) against the horizon, before and after the refit, one panel each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("block_px", "block position (px, pose head)"), ("agent_px", "agent position (px, agent head)"),
              ("slot_err", "slot error (relative, matched)"))
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
    for ax, (key, title) in zip(axes, panels, strict=True):
        h = np.arange(1, len(before[key]) + 1)
        ax.plot(h, before[key], "o-", ms=3, label="before")
        ax.plot(h, after[key], "o-", ms=3, label="after")
        if key == "block_px":
            ax.plot(h, before["block_copy_px"], "k--", label="copy-last")
        ax.set_xlabel("steps imagined")
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=8)
    fig.suptitle("held-out open-loop errors of the refit dynamics", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> None:
    p = refit_parser(__doc__, 2000, 1200, "windows encoded, 90%% fit / 10%% held out (by episode)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--w-heads", type=float, default=1.0, help="weight of the frozen heads' errors on imagined states")
    p.add_argument("--w-features", type=float, default=0.3,
                   help="weight of the imagined states' slot summary against the posteriors' (in units of its spread)")
    p.add_argument("--cache", default=None, help="file of the encoded windows: read if it was written for the same "
                   "model slot space, data, starts, context, horizon and seed, else written (encoding is most of the time)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--encode-only", action="store_true",
                   help="encode the windows into --cache and stop (several fits then read the one cache)")
    p.add_argument("--time-budget", type=float, default=None, metavar="SECONDS",
                   help="fit as many of --steps as this many seconds of training allow (the pace of the first steps "
                   "decides; the cosine schedule ends with them); encoding and evaluation come on top")
    args = p.parse_args(argv)
    for name in ("starts", "steps", "batch_size", "horizon", "context"):
        if getattr(args, name) < 1:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not (args.lr > 0 and np.isfinite(args.lr)):
        raise SystemExit(f"error: --lr must be a positive number, got {args.lr}")
    if args.time_budget is not None and not (args.time_budget > 0 and np.isfinite(args.time_budget)):
        raise SystemExit(f"error: --time-budget must be a positive number of seconds, got {args.time_budget}")
    if args.encode_only and not args.cache:
        raise SystemExit("error: --encode-only writes the windows to --cache; name the file")
    t0 = time.time()
    ck, model, clips = open_refit(args)
    # the windows are posteriors, which only the slot space's weights make: a cache stays valid across dynamics
    # refits of one model and is refused for another model, whatever the checkpoint's path
    key = {k: str(getattr(args, k)) for k in ("data", "starts", "context", "horizon", "seed")}
    key |= {"slot_space": slot_space_fingerprint(model), "frames": int(sum(clips.ep_len[e] for e in clips.episodes))}
    cached = torch.load(args.cache, weights_only=False) if args.cache and Path(args.cache).exists() else None
    if cached is not None and cached.get("key") == key:
        data, held = cached["train"], cached["held"]
        print(f"read the encoded windows from {args.cache}")
    else:
        train, val = clips.split(0.1, seed=0)
        try:
            batch = 128 if args.device.startswith("cuda") else 16  # windows encoded at once
            data = collect(model, train, args.starts, args.context, args.horizon, seed=args.seed, batch=batch)
            held = collect(model, val, max(32, args.starts // 10), args.context, args.horizon, seed=args.seed + 1,
                           batch=batch)
        except ValueError as e:
            raise SystemExit(f"error: {e}") from None
        if args.cache:
            save_atomic({"key": key, "train": data, "held": held}, args.cache)
    if args.encode_only:
        # a cache that was already valid was only read above: say where the windows are, not that they were written
        print(f"{data['slots'].shape[0]} + {held['slots'].shape[0]} encoded windows are in {args.cache} "
              f"({time.time() - t0:.0f}s)")
        return
    dev = next(model.parameters()).device
    data, held = ({k: v.to(dev) for k, v in d.items()} for d in (data, held))
    before = errors(model, held, args.context)
    log = fit(model, data, args.context, args.steps, args.batch_size, args.lr, args.w_heads, args.w_features,
              args.seed, time_budget_s=args.time_budget)
    after = errors(model, held, args.context)
    save_refit(ck, model, ("dynamics",), args, "dynamics_fit", t0, windows=int(data["slots"].shape[0]),
               horizon=args.horizon, steps=log[-1]["step"] + 1, time_budget_s=args.time_budget,
               batch_size=args.batch_size, lr=args.lr, w_heads=args.w_heads, w_features=args.w_features,
               seed=args.seed, held_out_before=before, held_out_after=after, log=log)
    plot_horizons(Path(args.out).with_suffix(".png"), before, after)
    shown = sorted({h for h in (1, 5, 10, args.horizon) if h <= args.horizon})
    print(f"copy-last block error (h = {', '.join(map(str, shown))}): "
          f"{[round(before['block_copy_px'][h - 1], 1) for h in shown]}")
    for name, e in (("before", before), ("after", after)):
        cols = {k: [round(v[h - 1], 3 if k == "slot_err" else 1) for h in shown] for k, v in e.items()
                if k != "block_copy_px"}
        print(f"held-out errors {name} (h = {', '.join(map(str, shown))}): {cols}")
    print(f"wrote {args.out} and its plot {Path(args.out).with_suffix('.png')} in {time.time() - t0:.0f}s")


if __name__ == "__main__":
    main()
