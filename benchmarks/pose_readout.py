"""Is the block pose in a checkpoint's slots, and which readout gets it out? Frozen slots, two readouts.

    python benchmarks/pose_readout.py --checkpoint PATH --data DIR [--frames 1500] [--steps 1500]

Encodes single frames with `model.observe` (the posterior the planners start from), then fits on
80% of them, with the model frozen: (a) `pooled`, the model's own head architecture (an MLP on the
alive-weighted mean and max over slots), from scratch; (b) `attention`, a per-slot MLP whose outputs
are averaged with a learned softmax over slots (a slot that holds the block can be picked out, where
pooling blurs it with the others). Reports the held-out block position (px), block angle (deg) and
agent position (px) errors of both, and of the checkpoint's own trained heads, beside predicting the mean.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from hclsm.data.clips import PushTClips  # noqa: E402
from hclsm.training.checkpoint import load_model  # noqa: E402
from hclsm.training.fit_heads import pose_errors  # noqa: E402


class AttentionReadout(nn.Module):
    """slots (B, N, d), alive (B, N) -> (B, out): softmax(score(slot) + log alive)-weighted per-slot MLP outputs."""

    def __init__(self, d: int, out: int):
        super().__init__()
        self.value = nn.Sequential(nn.Linear(d, 2 * d), nn.GELU(), nn.Linear(2 * d, out))
        self.score = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 1))

    def forward(self, slots, alive):
        w = torch.softmax(self.score(slots).squeeze(-1) + torch.log(alive.clamp_min(1e-4)), -1)
        return (w[..., None] * self.value(slots)).sum(-2)


def targets(env_state: np.ndarray) -> torch.Tensor:
    """(B, 10) -> (B, 6): block x, y (px / 256 - 1), cos, sin of its angle, agent x, y (px / 256 - 1)."""
    e = torch.as_tensor(env_state, dtype=torch.float32)
    return torch.stack([e[:, 0] / 256 - 1, e[:, 1] / 256 - 1, torch.cos(e[:, 2]), torch.sin(e[:, 2]),
                        e[:, 6] / 256 - 1, e[:, 7] / 256 - 1], 1)


def errors(pred: torch.Tensor, tgt: torch.Tensor) -> dict:
    pos, ang = pose_errors(pred[:, :4], tgt[:, :4])
    agent = ((pred[:, 4:6] - tgt[:, 4:6]) * 256).norm(dim=1).mean()
    return {"block_px": float(pos.mean()), "angle_deg": float(ang.mean()), "agent_px": float(agent)}


def fit(readout: nn.Module, inputs, tgt, train, steps: int, seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    opt = torch.optim.Adam(readout.parameters(), lr=2e-3)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = train[torch.randint(len(train), (256,), generator=g)]
        loss = ((readout(*(x[idx] for x in inputs)) - tgt[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return readout


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--data", required=True, help="dataset with observation.environment_state")
    p.add_argument("--frames", type=int, default=1500)
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    torch.set_flush_denormal(True)
    model = load_model(args.checkpoint, args.device).requires_grad_(False)
    clips = PushTClips.open(args.data)
    if not clips.has_env_state:
        raise SystemExit(f"error: {args.data} has no observation.environment_state (block pose targets)")
    rng = np.random.default_rng(0)
    rows = np.sort(rng.choice(len(clips.arrays["env_state"]), min(args.frames, len(clips.arrays["env_state"])), False))
    slots, alive = [], []
    with torch.no_grad():
        for chunk in np.array_split(rows, max(1, len(rows) // 64)):
            f = torch.from_numpy(np.asarray(clips.frames[chunk])).permute(0, 3, 1, 2)[:, None].to(args.device)
            st = model.observe(f)
            slots.append(st.slots.float().cpu())
            alive.append(st.alive.float().cpu())
    slots, alive = torch.cat(slots), torch.cat(alive)
    tgt = targets(clips.arrays["env_state"][rows])
    perm = torch.randperm(len(rows), generator=torch.Generator().manual_seed(0))
    n_train = int(0.8 * len(rows))
    train, val = perm[:n_train], perm[n_train:]
    model = model.cpu()
    feats = model._features(slots, alive)
    d = slots.shape[-1]
    torch.manual_seed(0)  # the readouts' initial weights: the same numbers on every run
    pooled = fit(nn.Sequential(nn.Linear(2 * d, d), nn.GELU(), nn.Linear(d, 6)), [feats], tgt, train, args.steps)
    torch.manual_seed(0)
    attn = fit(AttentionReadout(d, 6), [slots, alive], tgt, train, args.steps)
    with torch.no_grad():
        own = torch.cat([model.pose_head(feats), model.agent_head(feats)], 1)
        own[:, 4:6] = model.normalizer.unnormalize(own[:, 4:6]) / 256 - 1  # agent head: normalised action units
        rows_out = {"mean of the training targets": errors(tgt[train].mean(0).expand(len(val), -1), tgt[val]),
                    "checkpoint's own heads": errors(own[val], tgt[val]),
                    "pooled MLP (the model's head design), refit": errors(pooled(feats[val]), tgt[val]),
                    "attention over slots, fit": errors(attn(slots[val], alive[val]), tgt[val])}
    md = [f"Pose readout from frozen posterior slots: {args.checkpoint or 'shipped checkpoint'}, {len(rows)} frames "
          f"of {args.data} ({n_train} fit / {len(val)} held out), {args.steps} Adam steps per readout", "",
          "| readout | block position (px) | block angle (deg) | agent position (px) |", "|---|---|---|---|"]
    md += [f"| {k} | {v['block_px']:.1f} | {v['angle_deg']:.1f} | {v['agent_px']:.1f} |" for k, v in rows_out.items()]
    write_result("pose_readout", {"checkpoint": args.checkpoint, "data": args.data, "frames": len(rows),
                                  "steps": args.steps, "rows": rows_out}, "\n".join(md),
                 Path(args.out) if args.out else None)


if __name__ == "__main__":
    main()
