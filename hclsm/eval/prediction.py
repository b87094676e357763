"""Open-loop prediction quality: imagine 1/5/10/25 steps from real context frames, read the block pose
out of the imagined slots with a ridge probe fit on training slots, compare with copy-last-frame.

    python -m hclsm.eval.prediction --data DIR [--checkpoint PATH] [--starts 100]

The probe maps the model's permutation-invariant slot summary (alive-weighted mean and max over
slots) to (x, y, cos, sin) of the block; it is fit on the states `observe` gives after the same
3-frame context on training episodes (tracked slots differ from first-frame slots) and applied
unchanged to imagined slots of validation episodes. Row 0 is the probe on the context's own
posterior: the probe's error without any prediction. `head_pos` / `head_ang` are the same errors for
the model's own block-pose head (trained on posteriors; what the planners' costs read), and
`agent_head_pos` / `agent_copy_pos` the agent-position head's error (px) beside copy-last's.
`latent_err` / `latent_copy_err` read no probe or head: the imagined slots' distance to the posterior slots
of the true frames (the whole clip encoded with its actions, slots matched one to one), relative to the
posteriors' norm, beside the last context posterior's (copy-last in latent space); `latent_norm_ratio` is
the imagined slots' mean norm over the posteriors'. A probe or head error far above copy-last with a latent
error below it points at the readout; both above it, at the dynamics.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from hclsm.data.clips import PushTClips, draw, window_starts

HORIZONS = (1, 5, 10, 25)  # plus 0: the probe on the last context frame's posterior (probe quality alone)


def _target(env_state: np.ndarray) -> np.ndarray:
    return np.stack([env_state[:, 0], env_state[:, 1], np.cos(env_state[:, 2]), np.sin(env_state[:, 2])], 1)


@torch.no_grad()
def _context_features(model, clips, picks, context: int) -> tuple[np.ndarray, np.ndarray]:
    """Features of the state after observing `context` frames (with their actions) at each (episode, start),
    and the true env_state of the last context frame: probe inputs made the way evaluation makes them."""
    feats, states = [], []
    dev = next(model.parameters()).device
    for e, s in picks:
        ep = clips.episode(e)
        f = torch.from_numpy(ep["frames"][s:s + context]).permute(0, 3, 1, 2)[None].to(dev)
        a = model.normalizer.normalize(torch.from_numpy(ep["action"][s:s + context - 1]).double()).float()[None]
        st = model.observe(f, a.to(dev) if context > 1 else None)
        feats.append(model._features(st.slots, st.alive).float().cpu().numpy()[0])
        states.append(ep["env_state"][s + context - 1])
    return np.stack(feats), np.stack(states)


def _open_loop(model, ep: dict, s: int, context: int, horizon: int):
    """Observe frames s .. s+context-1 of an episode with their actions, then imagine `horizon` steps under the
    recorded actions -> (state after the context, imagined trajectory, (1, context + horizon - 1, 2) normalised
    actions on the model's device)."""
    dev = next(model.parameters()).device
    f = torch.from_numpy(ep["frames"][s:s + context]).permute(0, 3, 1, 2)[None].to(dev)
    acts = model.normalizer.normalize(torch.from_numpy(ep["action"][s:s + context + horizon - 1]).double())
    acts = acts.float()[None].to(dev)
    st = model.observe(f, acts[:, : context - 1])
    return st, model.imagine(st, acts[:, context - 1:]), acts


@torch.no_grad()
def _imagined_features(model, clips, picks, context: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Features of the posterior after `context` frames and of the `horizon` states imagined from it under the
    recorded actions, at each (episode, start), with the true env_state of each: (P * (horizon + 1), f), (.., 10)."""
    feats, states = [], []
    for e, s in picks:
        ep = clips.episode(e)
        st, traj, _ = _open_loop(model, ep, s, context, horizon)
        feats += [model._features(st.slots, st.alive).float().cpu().numpy(),
                  model._features(traj.slots[0], traj.alive[0]).float().cpu().numpy()]
        states.append(ep["env_state"][s + context - 1:s + context + horizon])
    return np.concatenate(feats), np.concatenate(states)


def fit_ridge(x: np.ndarray, y: np.ndarray, lam: float = 1e-2):
    mu, sd = x.mean(0), x.std(0)
    sd = np.maximum(sd, 0.05 * sd.mean() + 1e-8)  # near-constant features must not blow up off-distribution
    xs = np.c_[(x - mu) / sd, np.ones(len(x))]
    w = np.linalg.solve(xs.T @ xs + lam * len(x) * np.eye(xs.shape[1]), xs.T @ y)
    return lambda z: np.c_[(z - mu) / sd, np.ones(len(z))] @ w


def _errors(pred: np.ndarray, true_state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pos = np.linalg.norm(pred[:, :2] - true_state[:, :2], axis=1)
    ang = np.arctan2(pred[:, 3], pred[:, 2])
    d = np.abs((ang - true_state[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    return pos, np.degrees(d)


def _latent_errors(imagined: torch.Tensor, copy: torch.Tensor, post: torch.Tensor) -> dict:
    """(N, d) slot sets -> relative distances of the imagined and the copied set to the posterior set,
    each matched to it one to one (slot order is not identity across separately made sets)."""
    from hclsm.world_model.losses import gather_slots, match_slots

    def dist(a):
        m = gather_slots(post[None, None], match_slots(a[None, None], post[None, None]))[0, 0]
        return float((a - m).norm() / m.norm().clamp_min(1e-8))

    return {"latent_err": dist(imagined), "latent_copy_err": dist(copy),
            "latent_norm_ratio": float(imagined.norm(dim=-1).mean() / post.norm(dim=-1).mean().clamp_min(1e-8))}


def draw_frames(train, val, context: int, horizon: int, probe_frames: int, starts: int, seed: int):
    """-> (the probe's training (episode, start) posteriors, up to `probe_frames`; the validation (episode, start)
    open-loop windows, up to `starts`), drawn in that order from one generator seeded `seed`."""
    rng = np.random.default_rng(seed)
    fit = draw(rng, window_starts(train, context), probe_frames)
    cands = window_starts(val, context + horizon)
    if not cands:
        raise ValueError(f"validation episodes are shorter than context + {horizon} steps")
    return fit, draw(rng, cands, starts)


@torch.no_grad()
def evaluate(model, train, val, context: int = 3, starts: int = 100, probe_frames: int = 600, seed: int = 0,
             probe_fit: str = "posterior") -> dict:
    """probe_fit: "posterior" fits the probe on training posteriors only (the protocol's probe); "imagined" on
    training posteriors and the states imagined from them over 1..25 steps (probe_frames // 26 starts), so that the
    probe is not asked to read slots unlike any it was fit on."""
    if probe_fit not in ("posterior", "imagined"):
        raise ValueError(f"probe_fit must be 'posterior' or 'imagined', got {probe_fit!r}")
    H = max(HORIZONS)
    train_picks, pick = draw_frames(train, val, context, H, probe_frames, starts, seed)
    if probe_fit == "posterior":
        x, states = _context_features(model, train, train_picks, context)
    else:  # its own draw, so that the validation starts below are the posterior probe's
        long = draw(np.random.default_rng([seed, 1]), window_starts(train, context + H),
                    max(1, probe_frames // (H + 1)))
        x, states = _imagined_features(model, train, long, context, H)
    probe = fit_ridge(x, _target(states))
    dev = next(model.parameters()).device
    res = {h: {k: [] for k in ("model_pos", "model_ang", "head_pos", "head_ang", "copy_pos", "copy_ang",
                                                "agent_head_pos", "agent_copy_pos", "latent_err", "latent_copy_err",
                                                "latent_norm_ratio")} for h in (0, *HORIZONS)}
    for e, s in pick:
        ep = val.episode(e)
        st, traj, acts = _open_loop(model, ep, s, context, H)
        feats = model._features(traj.slots[0], traj.alive[0]).float().cpu().numpy()  # (H, 2d)
        post = model._features(st.slots, st.alive).float().cpu().numpy()  # (1, 2d): h = 0
        pred = np.concatenate([probe(post), probe(feats)])  # row h = h steps ahead
        # the model's own block-pose head (what the planners' costs read), px like the probe
        head = torch.cat([model.block_pose(st), model.block_pose(traj)[0]]).float().cpu().numpy()
        head[:, :2] = (head[:, :2] + 1.0) * 256.0
        agent = model.normalizer.unnormalize(torch.cat([model.agent_position(st), model.agent_position(traj)[0]]))
        agent = agent.double().cpu().numpy()  # (1 + H, 2) px: the agent-position head (P1's cost reads it)
        last = ep["env_state"][s + context - 1]
        # posteriors of the true frames context-1 .. context-1+H, tracked through the whole clip
        clip = torch.from_numpy(ep["frames"][s:s + context + H]).permute(0, 3, 1, 2)[None].to(dev)
        post_seq = model.encode_sequence(model._frames(clip), acts, need_state=False)["slots"][0, context - 1:]
        imag = torch.cat([st.slots, traj.slots[0]])  # (1 + H, N, d): row h = h steps ahead
        for h in (0, *HORIZONS):
            for k, v in _latent_errors(imag[h], post_seq[0], post_seq[h]).items():
                res[h][k].append(v)
            true = ep["env_state"][s + context - 1 + h][None]
            p, a = _errors(pred[h][None], true)
            c = _target(last[None])
            cp, ca = _errors(c, true)
            res[h]["model_pos"].append(p[0])
            res[h]["model_ang"].append(a[0])
            hp, ha = _errors(head[h][None], true)
            res[h]["head_pos"].append(hp[0])
            res[h]["head_ang"].append(ha[0])
            res[h]["agent_head_pos"].append(float(np.linalg.norm(agent[h] - true[0, 6:8])))
            res[h]["agent_copy_pos"].append(float(np.linalg.norm(last[6:8] - true[0, 6:8])))
            res[h]["copy_pos"].append(cp[0])
            res[h]["copy_ang"].append(ca[0])
    return {str(h): {k: float(np.mean(v)) for k, v in r.items()} | {"starts": len(pick)} for h, r in res.items()}


def main(argv=None) -> None:
    from hclsm.training.checkpoint import load_model

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="dataset with observation.environment_state")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--starts", type=int, default=100)
    p.add_argument("--probe-fit", choices=("posterior", "imagined"), default="posterior",
                   help="what the ridge probe is fit on: training posteriors (default), or those and the states "
                        "imagined from them over 1..25 steps")
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--seed", type=int, default=0,
                   help="draws the probe's training frames and the validation starts (the episode split stays)")
    args = p.parse_args(argv)
    clips = PushTClips.open(args.data)
    train, val = clips.split(args.val_fraction, seed=0)
    print(json.dumps(evaluate(load_model(args.checkpoint, args.device), train, val, starts=args.starts,
                                     seed=args.seed, probe_fit=args.probe_fit), indent=2))


if __name__ == "__main__":
    main()
