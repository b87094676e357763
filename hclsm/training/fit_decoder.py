"""Refit a trained model's broadcast decoder on its frozen slots, optionally with slot frames.

    python -m hclsm.training.fit_decoder --checkpoint checkpoints/hclsm_default.pt --data DIR --out NEW.pt
        [--slot-frames [--frame-pose-weight W]] [--starts 400] [--context 16] [--steps 3000] [--batch 32] [--lr 1e-3]

The shipped decoder draws the T-shaped block as a round blob (session 47's slot-mask figures), yet its frozen slots
say where the block is and how it points: readouts fit on them read it 9.6 px and 8.2 deg off (`benchmarks/
pose_readout.py --data data/val20`, this CPU, session 48). So the slots are kept and only the decoder learns, on the posteriors the model tracks along `context`-frame windows,
against their frames, with pretraining's reconstruction loss (squared error, pixels that differ from the data's
median frame weighted 1 + w_foreground). `--slot-frames` first gives the decoder `dec_slot_frames`
(hclsm.world_model.decoder): each slot also emits a position and a heading, and the pixels' coordinates in that
frame enter every stage; its new layers start at zero, so the fit starts from the decoder as it was. The slots,
dynamics and heads are untouched, so everything that reads slots reads the same ones; a frame decoder distilled
from the old decoder no longer matches (its fingerprint covers the decoder), so refit it with
hclsm.training.fit_frame_decoder.

Held out (a tenth of the episodes): the reconstruction error, and FG-ARI of the alpha masks against the
simulator's object masks with the alive slots (hclsm.eval.decomposition), before and after. Writes a copy of the
checkpoint with the new decoder (and the config, if --slot-frames changed it) and a `decoder_fit` record.

`--frame-pose-weight W` also pulls every slot's frame towards the block's recorded pose while fitting (state
supervision in the fit; drawing reads nothing but the slots), so that the heading need not be found from pixels.

Measured (session 48, `scripts/gpu_fit_decoder.sh`, H100): the held-out reconstruction error fell by a fifth
(0.00740 -> 0.0060, 3,000 steps of 32 frames) with and without slot frames and by a quarter with frames taught the
pose (0.0054, 4,000 steps), but FG-ARI did not rise (val20 0.826 -> 0.804 as it is, 0.809 with slot frames, 0.816
with the pose taught), and the block stayed a blob. Session 49 (`--frame-mlp 64 --frame-pose-weight 1`, H100): with a
per-pixel MLP on the frame coordinates and an MLP frame readout (`dec_frame_mlp`) FG-ARI rose to 0.833 / 0.784 on
val20 / val20b (0.826 / 0.759 before), the block's mask T-like but rounded. Session 50: that fit went on for 2,000
steps at lr 3e-4 (0.838 / 0.790 against 0.833 / 0.784 in the same call), and that decoder is shipped.

`--w-colour W` also penalises each slot's colour spread over its own mask (losses.mask_colour_spread): reconstruction
lets a slot claim pixels beside its object if it paints them their own colour, and FG-ARI counts them against it.
Session 50 (H100): it took the spread from 0.0109 to 0.0002 and lowered FG-ARI (0.825 / 0.774 at W = 0.5).
"""

from __future__ import annotations

import contextlib
import time

import numpy as np
import torch

from hclsm.training.fit_heads import open_refit, pick_windows, refit_parser, save_refit, window_batches
from hclsm.training.minibatch_fit import check_at_least_one, evaluated_progress, fit_minibatches
from hclsm.world_model.decoder import BroadcastDecoder
from hclsm.world_model.losses import (
    foreground_weights,
    frame_pose_loss,
    mask_colour_spread,
    pose_target,
    weighted_mse,
)

BLOCK_GRID = 24  # the block's pixels, pooled to 4 x 4 cells: enough to tell which slot paints it


def block_cells(env_states: np.ndarray) -> torch.Tensor:
    """(M, 10) simulator states -> (M, BLOCK_GRID, BLOCK_GRID) float16: the share of each cell the block covers."""
    from hclsm.envs import pusht_sim

    block = np.stack([pusht_sim.object_masks(st, supersample=1) == pusht_sim.BLOCK for st in env_states])
    pooled = torch.nn.functional.avg_pool2d(torch.from_numpy(block).float()[:, None], block.shape[-1] // BLOCK_GRID)
    return pooled[:, 0].half()


@torch.no_grad()
def collect(model, clips, starts: int, context: int, seed: int, batch: int = 16):
    """-> slots (M, N, d) float, alive (M, N) float, frames (M, 3, H, W) uint8, block poses (M, 4) (`pose_target`:
    x, y in the image's [-1, 1], cos, sin), block cells (M, BLOCK_GRID, BLOCK_GRID) (`block_cells`), all on the CPU:
    the posteriors of `starts` windows of `context` frames (M = starts * context), what observe tracks, the frames
    they encode, and the simulator's block pose and pixels in each."""
    dev = next(model.parameters()).device
    slots, alive, frames, poses, cells = [], [], [], [], []
    picks = pick_windows(clips, context, starts, seed)
    for eps, f, a in window_batches(model, clips, picks, context, context, batch):
        enc = model.encode_sequence(model._frames(f.to(dev)), a.to(dev))
        slots.append(enc["slots"].flatten(0, 1).float().cpu())
        alive.append(torch.sigmoid(enc["alive_logits"].flatten(0, 1).float()).cpu())
        frames.append(f.flatten(0, 1))
        states = np.concatenate([ep["env_state"][s:s + context] for ep, s in eps])
        poses.append(pose_target(torch.from_numpy(states)))
        cells.append(block_cells(states))
    return torch.cat(slots), torch.cat(alive), torch.cat(frames), torch.cat(poses), torch.cat(cells)


def recon_loss(decoder, slots, alive, frames, background, w_fg: float
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pretraining's reconstruction loss of (M, N, d) slots against (M, 3, H, W) uint8 frames, a mean over M, the
    decoder's alpha masks (M, N, H, W) and its slots' colours (M, N, 3, H, W)."""
    target = frames.float() / 255.0
    image, masks, rgb = decoder(slots, alive)
    w = foreground_weights(target[None], w_fg, background)[0]
    return weighted_mse(image, target, w).mean(), masks, rgb


def block_slot_weights(masks: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """Alpha masks (M, N, H, W), block cells (M, g, g) -> (M, N): the share of the block's pixels each slot paints
    (all zero where the block is out of view)."""
    pooled = torch.nn.functional.adaptive_avg_pool2d(masks.detach().float(), cells.shape[-1])
    c = cells.float()[:, None]
    return (pooled * c).sum((2, 3)) / c.sum((2, 3)).clamp_min(1e-6)


def with_slot_frames(model, frame_mlp: int = 0) -> None:
    """Give `model` a decoder with dec_slot_frames (and a per-pixel frame MLP of width `frame_mlp`, if > 0), its other
    weights the old decoder's (the new layers start at zero, so it draws as before)."""
    model.cfg = model.cfg.replace(dec_slot_frames=True, dec_frame_mlp=frame_mlp or model.cfg.dec_frame_mlp)
    old, dev = model.decoder, next(model.parameters()).device
    model.decoder = BroadcastDecoder(model.cfg).to(dev)
    missing, unexpected = model.decoder.load_state_dict(old.state_dict(), strict=False)
    assert not unexpected and all(k.startswith("frame") for k in missing), (missing, unexpected)


def main(argv=None) -> None:
    from hclsm.eval.decomposition import evaluate

    p = refit_parser(__doc__, 400, 3000, "windows to fit on (and a tenth as many, at least 32, held out)")
    p.set_defaults(context=16)
    p.add_argument("--batch", type=int, default=32, help="frames a step")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--slot-frames", action="store_true", help="give the decoder dec_slot_frames before fitting")
    p.add_argument("--frame-mlp", type=int, default=0, metavar="WIDTH",
                   help="also give the decoder a per-pixel MLP of this width on the pixels' coordinates in each slot's "
                        "frame (dec_frame_mlp; needs slot frames; default 0: none)")
    p.add_argument("--frame-pose-weight", type=float, default=0.0, metavar="W",
                   help="also pull every slot's frame towards the block's recorded pose, with this weight (needs slot "
                        "frames; state supervision while fitting, none when drawing; default 0: pixels alone)")
    p.add_argument("--frame-pose-slots", choices=("all", "block"), default="all",
                   help="with --frame-pose-weight: pull every slot's frame (all, session 48's) or only those of the "
                        "slots that paint the block, by the share of its pixels each paints (block)")
    p.add_argument("--w-foreground", type=float, default=None, metavar="W",
                   help="extra loss weight of pixels that differ from the data's median frame (default: the "
                        "checkpoint's w_foreground, pretraining's); 0 is plain squared error")
    p.add_argument("--w-colour", type=float, default=0.0, metavar="W",
                   help="also penalise, with this weight, each slot's colour spread over its own mask "
                        "(losses.mask_colour_spread: a slot that claims pixels beside its object must paint them "
                        "another colour than its own; default 0: none)")
    p.add_argument("--eval-frames", type=int, default=200, help="held-out frames FG-ARI is measured on")
    p.add_argument("--eval-every", type=int, default=500)
    args = p.parse_args(argv)
    t0 = time.time()
    ck, model, clips = open_refit(args)
    check_at_least_one(args, "starts", "context", "steps", "batch", "eval_frames", "eval_every")
    if not args.lr > 0:
        raise SystemExit(f"error: --lr {args.lr}: must be > 0")
    if args.w_foreground is not None and not args.w_foreground >= 0:
        raise SystemExit(f"error: --w-foreground {args.w_foreground}: must be >= 0")
    if not args.w_colour >= 0:
        raise SystemExit(f"error: --w-colour {args.w_colour}: must be >= 0")
    if args.slot_frames and model.cfg.dec_slot_frames:
        raise SystemExit(f"error: {args.checkpoint}'s decoder has slot frames already; leave out --slot-frames")
    if args.frame_mlp < 0 or (args.frame_mlp and (model.cfg.dec_frame_mlp or not (args.slot_frames or
                                                                               model.cfg.dec_slot_frames))):
        raise SystemExit(f"error: --frame-mlp {args.frame_mlp}: must be >= 0, and > 0 only with slot frames (add "
                         f"--slot-frames) on a decoder without a frame MLP (this one's: {model.cfg.dec_frame_mlp})")
    if args.frame_pose_weight < 0 or (args.frame_pose_weight > 0 and not (args.slot_frames or model.cfg.dec_slot_frames)):
        raise SystemExit(f"error: --frame-pose-weight {args.frame_pose_weight}: must be >= 0, and > 0 only with a "
                         f"decoder that has slot frames (add --slot-frames)")
    train, val = clips.split(0.1, seed=0)
    dev = next(model.parameters()).device
    x = collect(model, train, args.starts, args.context, seed=0)
    hx = collect(model, val, max(32, args.starts // 10), args.context, seed=1)
    background = (x[2][: 4096].float().median(0).values / 255.0).to(dev)  # the data's median frame, as the trainer's
    w_fg = model.cfg.w_foreground if args.w_foreground is None else args.w_foreground
    autocast = (torch.autocast("cuda", torch.bfloat16) if dev.type == "cuda" else contextlib.nullcontext())

    def held_out() -> dict:
        model.decoder.eval()
        recon, spread, pose, block_pose = [], [], [], []
        with torch.no_grad():
            for i in range(0, len(hx[0]), 64):
                slots, alive, frames, poses, cells = (t[i:i + 64].to(dev) for t in hx)
                loss, masks, rgb = recon_loss(model.decoder, slots, alive, frames, background, w_fg)
                recon.append(loss.item())
                spread.append(mask_colour_spread(masks, rgb).mean().item())
                if model.decoder.frame is not None:  # how far the slots' frames sit from the block (0 = on it)
                    pose.append(frame_pose_loss(model.decoder, slots, poses).item())
                    block_pose.append(frame_pose_loss(model.decoder, slots, poses,
                                                      block_slot_weights(masks, cells)).item())
        out = {"recon": float(np.mean(recon)), "colour_spread": float(np.mean(spread))}
        if pose:  # every slot's frame, and the frame of the slots that paint the block
            out.update(frame_pose=float(np.mean(pose)), block_frame_pose=float(np.mean(block_pose)))
        return out

    before = {**held_out(), **evaluate(model, val, args.eval_frames)}
    if args.slot_frames or args.frame_mlp:
        torch.manual_seed(0)  # the new layers' start: the same fit whatever ran before it in this process
        with_slot_frames(model, args.frame_mlp)
    model.decoder.requires_grad_(True)

    def loss_of(i):
        slots, alive, frames, poses, cells = (t[i].to(dev, non_blocking=True) for t in x)
        with autocast:
            loss, masks, rgb = recon_loss(model.decoder, slots, alive, frames, background, w_fg)
        if args.w_colour > 0:
            loss = loss + args.w_colour * mask_colour_spread(masks, rgb).mean()
        if args.frame_pose_weight > 0:
            weights = block_slot_weights(masks, cells) if args.frame_pose_slots == "block" else None
            loss = loss + args.frame_pose_weight * frame_pose_loss(model.decoder, slots, poses, weights)
        return loss

    on_step, history, bar = evaluated_progress(model.decoder, args.steps, args.eval_every, held_out, "decoder fit",
                                               lambda h, loss: {"loss": f"{loss:.5f}", "held_out": f"{h['recon']:.5f}"})
    fit_minibatches(model.decoder, len(x[0]), args.batch, loss_of, args.steps, args.lr, on_step=on_step)
    bar.close()
    model.decoder.requires_grad_(False)
    after = {**held_out(), **evaluate(model, val, args.eval_frames)}
    model = model.cpu()
    save_refit(ck, model, ("decoder",), args, "decoder_fit", t0, windows=args.starts, batch=args.batch, lr=args.lr,
               slot_frames=model.cfg.dec_slot_frames, frame_mlp=model.cfg.dec_frame_mlp,
               frame_pose_weight=args.frame_pose_weight,
               frame_pose_slots=args.frame_pose_slots, w_foreground=w_fg, w_colour=args.w_colour,
               held_out_before=before, held_out_after=after, history=history,
               date=time.strftime("%Y-%m-%d"))
    for name, e in (("before", before), ("after", after)):
        print(f"held out {name}: recon {e['recon']:.5f}, FG-ARI {e['fg_ari']:.3f} (median {e['fg_ari_median']:.3f}), "
              f"{e['alive_slots_mean']:.2f} alive")
    print(f"wrote {args.out} in {time.time() - t0:.0f}s")


if __name__ == "__main__":
    main()
