"""Refit a trained model's readout heads (agent position, block pose, reward) on the states planners see.

    python -m hclsm.training.fit_heads --checkpoint runs/small/model.pt --data DIR --out runs/small/model_heads.pt

During pretraining the heads read posteriors only, and they are trained jointly with a moving
encoder on small batches. Refitting the same head architecture on frozen slots recovers far more
(`python benchmarks/pose_readout.py --checkpoint checkpoints/hclsm_tiny_cpu.pt --data data/val20
--frames 1200 --steps 1000`, CPU, 2026-12-14: block 44.7 -> 28.0 px, angle 77 -> 35 deg), and
the planners' costs read *imagined* states, which drift away from posteriors. So: everything but
the heads stays frozen; the states are the posterior after a real `context`-frame history plus the
states `imagine` reaches from it under the recorded actions, 1..horizon steps ahead; the targets
are the simulator's values at those steps (needs observation.environment_state). The result is
a copy of the checkpoint with new head weights and a `head_fit` record of what was done.
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch

from hclsm.config import HCLSMConfig
from hclsm.data.clips import draw, window_starts
from hclsm.geometry import wrap_angle
from hclsm.training.checkpoint import CheckpointError, build_model, read, save_atomic
from hclsm.world_model.losses import pose_target

HEADS = ("agent_head", "pose_head", "reward_head")


def pick_windows(clips, span: int, starts: int, seed: int, first: int = 0) -> list[tuple[int, int]]:
    """`starts` distinct (episode, first frame) windows of `span` frames drawn at random (all there are if fewer),
    none starting before frame `first`; ValueError if no episode is long enough."""
    cands = window_starts(clips, span, first)
    if not cands:
        raise ValueError(f"no episode has the {first + span} frames a window needs (context + horizon"
                         f"{f' + {first}' if first else ''}); pass a smaller --horizon or --context")
    return draw(np.random.default_rng(seed), cands, starts)


def window_batches(model, clips, picks: list[tuple[int, int]], frames: int, span: int, batch: int):
    """Batches of `picks` ((episode, first frame) windows) -> (eps [(episode dict, first frame)], frames (B, frames, 3,
    H, W) uint8, actions (B, span - 1, 2) normalised), both on the CPU: what every refit encodes of a window, its first
    `frames` frames and its span - 1 recorded actions."""
    for i in range(0, len(picks), batch):
        eps = [(clips.episode(e), s) for e, s in picks[i:i + batch]]
        f = torch.from_numpy(np.stack([ep["frames"][s:s + frames] for ep, s in eps])).permute(0, 1, 4, 2, 3)
        a = torch.from_numpy(np.stack([ep["action"][s:s + span - 1] for ep, s in eps])).double()
        yield eps, f, model.normalizer.normalize(a).float()


@torch.no_grad()
def collect(model, clips, starts: int, context: int, horizon: int, seed: int, batch: int = 32):
    """Features (M, horizon + 1, 2d) of the posterior (h = 0) and imagined states, and their targets:
    agent (M, H+1, 2) normalised, pose (M, H+1, 4), reward (M, H+1) (coverage / 0.95 of that state)."""
    dev = next(model.parameters()).device
    span = context + horizon
    picks = pick_windows(clips, span, starts, seed, first=1)  # the reward target reads the row before a window
    feats, agent, pose, reward = [], [], [], []
    for eps, f, a in window_batches(model, clips, picks, context, span, batch):
        a = a.to(dev)
        st = model.observe(f.to(dev), a[:, : context - 1])
        traj = model.imagine(st, a[:, context - 1:])
        slots = torch.cat([st.slots[:, None], traj.slots], 1)
        alive = torch.cat([st.alive[:, None], traj.alive], 1)
        feats.append(model._features(slots, alive).float().cpu())
        rows = [slice(s + context - 1, s + span) for _, s in eps]  # the frames of h = 0..horizon
        env = torch.from_numpy(np.stack([ep["env_state"][r] for (ep, _), r in zip(eps, rows, strict=True)]))
        agent.append(model.normalizer.normalize(env[..., 6:8].double()).float())
        pose.append(pose_target(env))
        # next.reward at row t is the coverage after action t: the state at row t + 1's reward is row t's
        reward.append(torch.from_numpy(np.stack([ep["reward"][r.start - 1: r.stop - 1] for (ep, _), r
                                                 in zip(eps, rows, strict=True)])).float())
    return torch.cat(feats), torch.cat(agent), torch.cat(pose), torch.cat(reward)


def pose_errors(pred: torch.Tensor, true: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Block poses (..., 4) as `pose_target` gives them (x/256 - 1, y/256 - 1, cos, sin) -> per-element
    position error (px) and wrapped angle error (deg)."""
    ang = torch.atan2(pred[..., 3], pred[..., 2]) - torch.atan2(true[..., 3], true[..., 2])
    ang = torch.rad2deg(wrap_angle(ang)).abs()
    return ((pred[..., :2] - true[..., :2]) * 256).norm(dim=-1), ang


def errors(model, feats, agent, pose, reward) -> dict:
    """Per-horizon errors of the model's heads: agent and block position (px), block angle (deg), reward (abs)."""
    with torch.no_grad():
        pa = model.normalizer.unnormalize(model.agent_head(feats).float())
        ta = model.normalizer.unnormalize(agent)
        pp, r = model.pose_head(feats).float(), torch.sigmoid(model.reward_head(feats).squeeze(-1).float())
    pos, ang = pose_errors(pp, pose)
    return {"agent_px": (pa - ta).norm(dim=-1).mean(0).tolist(), "block_px": pos.mean(0).tolist(),
            "angle_deg": ang.mean(0).tolist(), "reward_abs": (r - reward).abs().mean(0).tolist()}


def fit(model, feats, agent, pose, reward, steps: int, lr: float = 1e-3, seed: int = 0) -> None:
    """Adam on the three heads only, every horizon weighted alike (the losses of pretraining's heads)."""
    torch.manual_seed(seed)
    params = [p for h in HEADS for p in getattr(model, h).parameters()]
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    x, n = feats.flatten(0, 1), feats.shape[0] * feats.shape[1]
    ya, yp, yr = agent.flatten(0, 1), pose.flatten(0, 1), reward.flatten(0, 1)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        i = torch.randint(n, (512,), generator=g)
        loss = ((model.agent_head(x[i]).float() - ya[i]) ** 2).mean() \
            + ((model.pose_head(x[i]).float() - yp[i]) ** 2).mean() \
            + ((torch.sigmoid(model.reward_head(x[i]).squeeze(-1).float()) - yr[i]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()


def with_weights(ck: dict, model, modules: tuple[str, ...]) -> dict:
    """A copy of checkpoint dict `ck` whose weights of the named top-level modules are the model's, every weight on the
    CPU (a refit on a GPU wrote CUDA tensors until session 47, which a plain torch.load cannot read without one).
    A weight the checkpoint lacks (a layer the refit added) is stored in the dtype of the checkpoint's others."""
    out = copy.copy(ck)
    out["model"] = {k: v.detach().to("cpu", copy=True) for k, v in ck["model"].items()}
    dtype = next(v.dtype for v in ck["model"].values() if v.is_floating_point())
    for k, v in model.state_dict().items():
        if k.split(".")[0] in modules:
            out["model"][k] = v.detach().to("cpu", ck["model"][k].dtype if k in ck["model"] else dtype, copy=True)
    return out


def save_refit(ck: dict, model, modules: tuple[str, ...], args, key: str, t0: float, **fields) -> None:
    """Write to args.out (temp file + rename) a copy of checkpoint `ck` with the model's weights of `modules`
    (`with_weights`), its config where the refit changed it, and under `key` the refit's record: where it came from
    (args.checkpoint, args.data), args.context and args.steps, then `fields` (which may replace any of them), then the
    wall time since t0."""
    out = with_weights(ck, model, modules)
    if model.cfg != HCLSMConfig.from_dict(ck["config"]):
        out["config"] = model.cfg.to_dict()
    out[key] = {"from": str(args.checkpoint), "data": str(args.data), "context": args.context, "steps": args.steps,
                **fields, "wall_s": time.time() - t0}
    save_atomic(out, args.out)


def refit_parser(doc: str, starts: int, steps: int, starts_help: str) -> argparse.ArgumentParser:
    """The options every refit of a trained checkpoint shares (this module's and fit_dynamics')."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="dataset with observation.environment_state (the targets)")
    p.add_argument("--out", required=True, help="new checkpoint (the input is never overwritten)")
    p.add_argument("--starts", type=int, default=starts, help=starts_help)
    p.add_argument("--context", type=int, default=3)
    p.add_argument("--horizon", type=int, default=25)
    p.add_argument("--steps", type=int, default=steps)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    return p


def open_refit(args):
    """-> (checkpoint dict, its model frozen on args.device, the dataset): the inputs of a refit, or SystemExit naming
    what is wrong (--out equal to --checkpoint, an unreadable checkpoint or dataset, a dataset without targets)."""
    from hclsm.data.clips import DatasetError, PushTClips

    if str(args.out) == str(args.checkpoint):
        raise SystemExit("error: --out must differ from --checkpoint (the trained checkpoint is kept)")
    torch.set_flush_denormal(True)
    try:
        ck = read(args.checkpoint)
        model = build_model(ck, args.checkpoint, args.device).requires_grad_(False)
        clips = PushTClips.open(args.data)
    except (CheckpointError, DatasetError) as e:
        raise SystemExit(f"error: {e}") from None
    if not clips.has_env_state:
        raise SystemExit(f"error: {args.data} has no observation.environment_state; the targets come from it")
    return ck, model, clips


def main(argv=None) -> None:
    args = refit_parser(__doc__, 2000, 3000, "(episode, start) pairs, 90%% fit / 10%% held out").parse_args(argv)
    t0 = time.time()
    ck, model, clips = open_refit(args)
    train, val = clips.split(0.1, seed=0)
    data = collect(model, train, args.starts, args.context, args.horizon, seed=0)
    held = collect(model, val, max(64, args.starts // 10), args.context, args.horizon, seed=1)
    model = model.cpu()
    before, fit_before = errors(model, *held), errors(model, *data)
    for h in HEADS:
        getattr(model, h).requires_grad_(True)
    fit(model, *data, steps=args.steps)
    after, fit_after = errors(model, *held), errors(model, *data)
    save_refit(ck, model, HEADS, args, "head_fit", t0, starts=len(data[0]), horizon=args.horizon,
               held_out_before=before, held_out_after=after, fit_before=fit_before, fit_after=fit_after)
    shown = sorted({h for h in (0, 1, 5, 10, args.horizon) if h <= args.horizon})
    for name, e in (("before", before), ("after", after)):
        cols = {k: [round(v[h], 3 if k == "reward_abs" else 1) for h in shown] for k, v in e.items()}
        print(f"held-out errors {name} (h = {', '.join(map(str, shown))}): {cols}")
    print(f"wrote {args.out} in {time.time() - t0:.0f}s")


if __name__ == "__main__":
    main()
