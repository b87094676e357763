"""Refit a trained model's existence head so that a slot stays alive only when the frame needs it.

    python -m hclsm.training.fit_existence --checkpoint checkpoints/hclsm_default.pt --data DIR --out NEW.pt

The shipped model was pretrained with existence_target="unbiased": a slot lives while it is the most visible slot
at >= min_owned_pixels pixels. It paints the white table with two slots that split its pixels between them, so
both stay alive (5.06 of 6 alive against 3 objects + the table). `losses.slots_needed` asks instead whether a
smallest set of slots that paints the frame as all of them do needs the slot. Fine-tuning the whole model with
that target (H200, session 47) taught the duplicate to die (3.98 alive) but also moved the decomposition (FG-ARI
0.720 against 0.826, and 0.699 for the same fine-tune with the old target). So here only the existence head
learns, on frozen slots: the slots, decoder and dynamics stay as they are, and the head reads the same slots
the model tracks and imagines: the posteriors along `context`-frame windows and the states `imagine` reaches
from their last frame under the recorded actions, 1..horizon steps on. The target of every state is
`slots_needed` of what the decoder paints with all its slots alive. Which slots are dead decides where tracking
gives a dead slot to a token no alive slot explains (births), so the states depend on the head: each of `rounds`
rounds collects new states with the head of the round before and goes on fitting it. Writes a copy of the
checkpoint with the new head and an `existence_fit` record.
"""

from __future__ import annotations

import time

import torch
import torch.nn.functional as F

from hclsm.training.fit_heads import open_refit, pick_windows, refit_parser, save_refit, window_batches
from hclsm.training.minibatch_fit import fit_minibatches
from hclsm.world_model.losses import slots_needed


@torch.no_grad()
def needed_targets(model, slots: torch.Tensor, batch: int = 64) -> torch.Tensor:
    """(M, N, d) slot sets -> (M, N) bool: slots_needed of what the decoder paints with every slot alive."""
    cfg, out = model.cfg, []
    for s in slots.split(batch):
        ones = torch.ones(s.shape[:2], device=s.device)
        _, masks, rgb = model.decoder(s, ones)
        out.append(slots_needed(masks, rgb, ones, cfg.min_owned_pixels, cfg.needed_change))
    return torch.cat(out)


@torch.no_grad()
def collect(model, clips, starts: int, context: int, horizon: int, seed: int, batch: int = 16):
    """-> slots (M, N, d) on the CPU, their targets (M, N) bool: posteriors of `starts` windows' `context` frames and
    the imagined states of the next `horizon` steps (M = starts * (context + horizon))."""
    dev = next(model.parameters()).device
    span = context + horizon
    slots = []
    picks = pick_windows(clips, span, starts, seed)
    for _, f, a in window_batches(model, clips, picks, context, span, batch):
        f, a = f.to(dev), a.to(dev)
        enc = model.encode_sequence(model._frames(f), a[:, : context - 1])  # what observe(f, a[:, :context - 1]) runs
        traj = model.imagine(model.last_state(enc), a[:, context - 1:])
        slots.append(torch.cat([enc["slots"], traj.slots], 1).flatten(0, 1).float())
    slots = torch.cat(slots)
    return slots.cpu(), needed_targets(model, slots).cpu()


def agreement(head, slots: torch.Tensor, need: torch.Tensor, threshold: float) -> dict:
    """How the head's alive slots (p > threshold) compare with the targets: their mean counts per state and the
    share of slots where the two agree."""
    with torch.no_grad():
        alive = torch.sigmoid(head(slots).squeeze(-1).float()) > threshold
    return {"alive_mean": float(alive.float().sum(1).mean()), "needed_mean": float(need.float().sum(1).mean()),
            "agree": float((alive == need).float().mean())}


def main(argv=None) -> None:
    p = refit_parser(__doc__, 400, 2000, "windows to fit on (and a tenth as many, at least 32, held out)")
    p.set_defaults(horizon=8, context=16)
    p.add_argument("--rounds", type=int, default=2, help="collect-and-fit rounds (each collects with the last head)")
    args = p.parse_args(argv)
    t0 = time.time()
    ck, model, clips = open_refit(args)
    if args.context < 1 or args.horizon < 0 or args.rounds < 1:
        raise SystemExit(f"error: --context and --rounds must be >= 1 and --horizon >= 0, got {args.context}, "
                         f"{args.rounds} and {args.horizon}")
    train, val = clips.split(0.1, seed=0)
    head, thr, dev = model.slot_attention.exist, model.cfg.alive_threshold, next(model.parameters()).device
    held = max(32, args.starts // 10)
    rounds = []
    for r in range(args.rounds):  # every round draws new windows (seeds 2r, 2r + 1) and tracks with the last head
        x, y = collect(model, train, args.starts, args.context, args.horizon, seed=2 * r)
        hx, hy = collect(model, val, held, args.context, args.horizon, seed=2 * r + 1)
        head.cpu()  # the states are on the CPU; the fit is small
        rounds.append({"held_out_before": agreement(head, hx, hy, thr), "fit_before": agreement(head, x, y, thr)})
        head.requires_grad_(True)
        flat_x, flat_y = x.flatten(0, 1), y.flatten(0, 1).float()
        fit_minibatches(head, len(flat_x), 512,
                        lambda i, fx=flat_x, fy=flat_y: F.binary_cross_entropy_with_logits(
                            head(fx[i]).squeeze(-1).float(), fy[i]),
                        args.steps, lr=1e-3, seed=r)
        head.requires_grad_(False)
        rounds[-1].update(held_out_after=agreement(head, hx, hy, thr), fit_after=agreement(head, x, y, thr))
        head.to(dev)
        print(f"round {r + 1}: held out {rounds[-1]['held_out_before']['alive_mean']:.2f} -> "
              f"{rounds[-1]['held_out_after']['alive_mean']:.2f} alive a state, "
              f"{rounds[-1]['held_out_before']['needed_mean']:.2f} needed")
    # the last head on held-out states it tracked and imagined itself
    hx, hy = collect(model, val, held, args.context, args.horizon, seed=2 * args.rounds + 1)
    model = model.cpu()
    before, fit_before = rounds[0]["held_out_before"], rounds[0]["fit_before"]
    after, fit_after = agreement(head, hx, hy, thr), rounds[-1]["fit_after"]
    save_refit(ck, model, ("slot_attention",), args, "existence_fit", t0, windows=args.starts, horizon=args.horizon,
               rounds=rounds, target="slots_needed", needed_change=model.cfg.needed_change, held_out_before=before,
               held_out_after=after, fit_before=fit_before, fit_after=fit_after)
    for name, e in (("before", before), ("after, on states the new head tracked", after)):
        print(f"held out {name}: {e['alive_mean']:.2f} alive a state, {e['needed_mean']:.2f} needed, "
              f"{100 * e['agree']:.1f}% of slots agree")
    print(f"wrote {args.out} in {time.time() - t0:.0f}s")


if __name__ == "__main__":
    main()
