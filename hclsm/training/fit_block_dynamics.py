"""Fit the block's contact dynamics (hclsm.world_model.block_dynamics) to a dataset's simulator states.

    python -m hclsm.training.fit_block_dynamics --data data/states_4000 --val-data data/val20 --out runs/block_dynamics.pt --steps 20000
    python -m hclsm.training.fit_block_dynamics --data ... --device cuda   # on a GPU

(data/states_4000 is `python -m hclsm.data.generate --out data/states_4000 --episodes 4000
--episode-len 150 --seed 31337 --workers 2 --no-images --policy-mix explore=0.2,pusher=0.4,random=0.1,blocks=0.3`,
6.5 min on this 2-core CPU)

Uses `observation.environment_state` (block pose), `observation.state` (agent) and `action`, so it needs
datasets from `python -m hclsm.data.generate` (lerobot/pusht has no block states); states-only datasets
(`--no-images`) do, and no frame is decoded (hclsm.data.states). The loss is the error of `--unroll`-step
open-loop rollouts under the recorded agent positions. Held out: the mean T-keypoint distance (px) after 1 step
(pushed steps only) and after 25 steps, beside copy-last's (the block stays put), written into the file's
`fit` record, and a PNG of them along training beside the file. Nothing is written unless training finishes.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch

from hclsm.geometry import wrap_angle
from hclsm.planners.costs import pose_distance
from hclsm.training.minibatch_fit import (
    check_at_least_one,
    evaluated_progress,
    fit_minibatches,
    fit_parser,
    fit_record,
    plot_history,
    train_and_val,
)
from hclsm.world_model.block_dynamics import (
    BlockDynamics,
    BlockDynamicsConfig,
    save_block_dynamics,
    wall_clearance,
)


def episodes_of(clips) -> list[dict[str, torch.Tensor]]:
    """Per episode: block (L, 3) px/rad, agent (L, 2) px, action (L, 2) px (float32)."""
    if not clips.has_env_state:
        raise ValueError(f"{clips.root} has no observation.environment_state, where the block pose comes from; "
                         f"use a dataset from `python -m hclsm.data.generate`")
    out = []
    for e in clips.episodes:
        ep = clips.episode(int(e))
        out.append({"block": torch.tensor(ep["env_state"][:, :3], dtype=torch.float32),
                    "agent": torch.tensor(ep["state"], dtype=torch.float32),
                    "action": torch.tensor(ep["action"], dtype=torch.float32)})
    return out


def windows(episodes: list[dict], length: int, stride: int = 1) -> dict[str, torch.Tensor]:
    """Every `length`-step stretch t..t+length (t >= 1, so the agent at t-1 exists), stacked:
    block (W, length+1, 3), agent (W, length+2, 2) from t-1, action (W, length, 2)."""
    b, p, a = [], [], []
    for ep in episodes:
        L = len(ep["block"])
        for t in range(1, L - length, stride):
            b.append(ep["block"][t:t + length + 1])
            p.append(ep["agent"][t - 1:t + length + 1])
            a.append(ep["action"][t:t + length])
    if not b:
        raise ValueError(f"no episode is longer than {length + 1} steps; use --unroll below the episode length")
    return {"block": torch.stack(b), "agent": torch.stack(p), "action": torch.stack(a)}


def rollout(model: BlockDynamics, w: dict[str, torch.Tensor]) -> torch.Tensor:
    """Open loop from each window's first block pose under its recorded agent -> (W, length, 3) poses."""
    return model.rollout(w["block"][:, 0], w["agent"][:, 0], w["agent"][:, 1], w["agent"][:, 2:], w["action"])


def pose_error(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (...,) squared error in T-bar units: position / 60 px and angle (rad), wrapped."""
    d = pred - true
    ang = wrap_angle(d[..., 2])
    return ((d[..., :2] / 60.0) ** 2).sum(-1) + ang ** 2


@torch.no_grad()
def held_out_errors(model: BlockDynamics, one: dict, long: dict) -> dict:
    """one: 1-step windows, long: 25-step windows -> mean keypoint distances (px), the model's and copy-last's."""
    p1 = rollout(model, one)[:, 0]
    true1, start1 = one["block"][:, 1], one["block"][:, 0]
    pushed = (true1 - start1).abs().amax(-1) > 1e-3
    at_wall = pushed & (torch.minimum(wall_clearance(start1), wall_clearance(true1)) < 3.0)
    p25 = rollout(model, long)[:, -1]
    true25, start25 = long["block"][:, -1], long["block"][:, 0]
    # 25-step windows in which the T goes 15 px or more through a wall at some step (P1's goals that every
    # planner version misses lie so, session 28)
    through = wall_clearance(long["block"]).amin(-1) < -15.0
    return {"step1_px": pose_distance(p1[pushed], true1[pushed]).mean().item(),
            "step1_copy_px": pose_distance(start1[pushed], true1[pushed]).mean().item(),
            # pushed steps that start or end with the T within 3 px of a wall or through it
            "step1_wall_px": pose_distance(p1[at_wall], true1[at_wall]).mean().item() if at_wall.any() else float("nan"),
            "step1_wall_frac": at_wall.float().sum().item() / max(int(pushed.sum()), 1),
            "step25_px": pose_distance(p25, true25).mean().item(),
            "step25_copy_px": pose_distance(start25, true25).mean().item(),
            "step25_through_px": (pose_distance(p25[through], true25[through]).mean().item() if through.any()
                                  else float("nan")),
            "step25_through_windows": int(through.sum()),
            # steps the contact mask holds still although the block moved (the model cannot mend these)
            "missed_push_frac": (~model.contact(start1, *one["agent"].unbind(1), one["action"][:, 0]) & pushed)
            .float().sum().item() / max(int(pushed.sum()), 1)}


def fit(model: BlockDynamics, w: dict, steps: int, batch: int = 256, lr: float = 1e-3, seed: int = 0,
        on_step=None) -> None:
    """`fit_minibatches` on pose_error summed over each window's rollout; on_step(step, loss) after each step."""

    def loss_of(i):
        i = i.to(w["block"].device)  # the indices come from a seeded CPU generator, the windows may be on a GPU
        sub = {k: v[i] for k, v in w.items()}
        return pose_error(rollout(model, sub), sub["block"][:, 1:]).mean()

    fit_minibatches(model, len(w["block"]), batch, loss_of, steps, lr, seed, on_step)


def plot_errors(path: Path, history: list[dict]) -> None:
    curves = [("step1_px", "1 step", "-o", "step1_copy_px"), ("step1_wall_px", "1 step, T at a wall", "-^", None),
              ("step25_px", "25 steps", "-s", "step25_copy_px")]
    plot_history(path, history, curves, "block dynamics under the recorded agent, held-out episodes",
                 "held-out keypoint error (px)")


def main(argv=None) -> dict:
    from hclsm.data.clips import DatasetError
    from hclsm.data.states import StateEpisodes

    p = fit_parser(__doc__.split("\n\n")[0], "checkpoints/block_dynamics.pt", batch=256, lr=1e-3)
    # 8 stays the default. On 600k states-only steps (CPU, 2026-12-15) unroll 1 fits the one step better (held
    # out 2.07-2.09 px after 20k steps of training, 1.82 after 80k; unroll 8 after 20k, in a prototype fit on
    # equivalent data: 2.97) and 25 open-loop steps worse (36.7-41.3 px against 29.8). In P2 (seeds 1000-1019)
    # the 80k-step unroll-1 fit solved 5/20, as the shipped unroll-8 fit (results/default_2026-12-15/p2_session13).
    # Unroll 8 for 20k steps on 514k windows (session 20): 25 steps 30.3-32.4 px against the shipped 38.0-38.9, and
    # P1 worse, 69 of 100 pairs against 77 (results/default_2026-12-18/p1_session20)
    p.add_argument("--unroll", type=int, default=8, help="env steps per training rollout")
    p.add_argument("--hidden", type=int, default=BlockDynamicsConfig.hidden)
    p.add_argument("--layers", type=int, default=BlockDynamicsConfig.layers)
    p.add_argument("--walls", action="store_true", help="give the network the two nearest walls (BlockDynamicsConfig.walls)")
    p.add_argument("--wall-range-px", type=float, default=BlockDynamicsConfig.wall_range_px,
                   help="with --walls: how near a wall must come to show in the inputs")
    p.add_argument("--device", default="cpu", help="where to train (cuda: the windows and the model go there); "
                   "the file written is the same either way, loaded on the CPU")
    args = p.parse_args(argv)
    check_at_least_one(args, "steps", "unroll", "batch", "eval_every", "hidden", "layers")
    if args.wall_range_px <= 0:
        raise SystemExit(f"error: --wall-range-px {args.wall_range_px}: must be > 0 (px)")
    try:  # before the data are read: a bad device should not cost their loading
        device = torch.device(args.device)
    except RuntimeError as e:
        raise SystemExit(f"error: --device {args.device}: {e}; use cpu or cuda") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"error: --device {args.device}: no CUDA device here; use --device cpu")
    t0 = time.time()
    try:
        train, val = train_and_val(args, StateEpisodes.open)
        train_eps = [e for c in train for e in episodes_of(c)]
        val_eps = [e for c in val for e in episodes_of(c)]
        w = windows(train_eps, args.unroll)
        one, long = windows(val_eps, 1), windows(val_eps, 25, stride=5)
    except (DatasetError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    w, one, long = ({k: v.to(device) for k, v in d.items()} for d in (w, one, long))
    torch.manual_seed(args.seed)
    model = BlockDynamics(BlockDynamicsConfig(hidden=args.hidden, layers=args.layers, walls=args.walls,
                                              wall_range_px=args.wall_range_px)).to(device)
    on_step, history, bar = evaluated_progress(
        model, args.steps, args.eval_every, lambda: held_out_errors(model, one, long), "fit_block_dynamics",
        lambda h, loss: {"loss": f"{loss:.4f}", "step1": f"{h['step1_px']:.2f}px", "step25": f"{h['step25_px']:.1f}px"})

    fit(model, w, args.steps, args.batch, args.lr, args.seed, on_step)
    bar.close()
    h = history[-1]
    record = fit_record(args, history, t0, train_windows=len(w["block"]), unroll=args.unroll, device=str(device))
    out = Path(args.out)
    save_block_dynamics(model.cpu(), out, record)
    plot_errors(out.with_suffix(".png"), history)
    print(f"held-out keypoint error: 1 pushed step {h['step1_px']:.2f} px (copy-last {h['step1_copy_px']:.2f}), "
          f"at a wall {h['step1_wall_px']:.2f} px, 25 steps {h['step25_px']:.1f} px (copy-last {h['step25_copy_px']:.1f}); pushes the contact mask misses "
          f"{100 * h['missed_push_frac']:.1f}%; wrote {out} and {out.with_suffix('.png')} in {time.time() - t0:.0f} s")
    return record


if __name__ == "__main__":
    main()
