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
with the pose taught), and the block stayed a blob; so the shipped model keeps its decoder.
"""

from __future__ import annotations

import contextlib
import time

import numpy as np
import torch

from hclsm.training.fit_heads import open_refit, pick_windows, refit_parser, save_refit, window_batches
from hclsm.training.minibatch_fit import check_at_least_one, evaluated_progress, fit_minibatches
from hclsm.world_model.decoder import BroadcastDecoder
from hclsm.world_model.losses import foreground_weights, pose_target, weighted_mse


@torch.no_grad()
def collect(model, clips, starts: int, context: int, seed: int, batch: int = 16):
    """-> slots (M, N, d) float, alive (M, N) float, frames (M, 3, H, W) uint8, block poses (M, 4) (`pose_target`:
    x, y in the image's [-1, 1], cos, sin), all on the CPU: the posteriors of `starts` windows of `context` frames
    (M = starts * context), what observe tracks, the frames they encode and the simulator's block pose in each."""
    dev = next(model.parameters()).device
    slots, alive, frames, poses = [], [], [], []
    picks = pick_windows(clips, context, starts, seed)
    for eps, f, a in window_batches(model, clips, picks, context, context, batch):
        enc = model.encode_sequence(model._frames(f.to(dev)), a.to(dev))
        slots.append(enc["slots"].flatten(0, 1).float().cpu())
        alive.append(torch.sigmoid(enc["alive_logits"].flatten(0, 1).float()).cpu())
        frames.append(f.flatten(0, 1))
        poses.append(pose_target(torch.from_numpy(np.stack([ep["env_state"][s:s + context] for ep, s in eps]))
                                 ).flatten(0, 1))
    return torch.cat(slots), torch.cat(alive), torch.cat(frames), torch.cat(poses)


def recon_loss(decoder, slots, alive, frames, background, w_fg: float) -> torch.Tensor:
    """Pretraining's reconstruction loss of (M, N, d) slots against (M, 3, H, W) uint8 frames, a mean over M."""
    target = frames.float() / 255.0
    image = decoder(slots, alive)[0]
    w = foreground_weights(target[None], w_fg, background)[0]
    return weighted_mse(image, target, w).mean()


def frame_pose_loss(decoder, slots, poses) -> torch.Tensor:
    """How far the frame of every slot (B, N, d) is from the block's pose (B, 4), a mean over slots: the squared
    position error in the image's [-1, 1] plus 1 - cos of the heading error."""
    raw = decoder.frame(slots.flatten(0, 1)).float()
    target = poses.repeat_interleave(slots.shape[1], 0)
    heading = torch.nn.functional.normalize(raw[:, 2:4], dim=1, eps=1e-6)
    return ((torch.tanh(raw[:, :2]) - target[:, :2]) ** 2).sum(1).mean() + (1 - (heading * target[:, 2:]).sum(1)).mean()


def with_slot_frames(model) -> None:
    """Give `model` a decoder with dec_slot_frames, its other weights the old decoder's (the new layers start at
    zero, so it draws as before)."""
    model.cfg = model.cfg.replace(dec_slot_frames=True)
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
    p.add_argument("--frame-pose-weight", type=float, default=0.0, metavar="W",
                   help="also pull every slot's frame towards the block's recorded pose, with this weight (needs slot "
                        "frames; state supervision while fitting, none when drawing; default 0: pixels alone)")
    p.add_argument("--eval-frames", type=int, default=200, help="held-out frames FG-ARI is measured on")
    p.add_argument("--eval-every", type=int, default=500)
    args = p.parse_args(argv)
    t0 = time.time()
    ck, model, clips = open_refit(args)
    check_at_least_one(args, "starts", "context", "steps", "batch", "eval_frames", "eval_every")
    if not args.lr > 0:
        raise SystemExit(f"error: --lr {args.lr}: must be > 0")
    if args.slot_frames and model.cfg.dec_slot_frames:
        raise SystemExit(f"error: {args.checkpoint}'s decoder has slot frames already; leave out --slot-frames")
    if args.frame_pose_weight < 0 or (args.frame_pose_weight > 0 and not (args.slot_frames or model.cfg.dec_slot_frames)):
        raise SystemExit(f"error: --frame-pose-weight {args.frame_pose_weight}: must be >= 0, and > 0 only with a "
                         f"decoder that has slot frames (add --slot-frames)")
    train, val = clips.split(0.1, seed=0)
    dev = next(model.parameters()).device
    x = collect(model, train, args.starts, args.context, seed=0)
    hx = collect(model, val, max(32, args.starts // 10), args.context, seed=1)
    background = (x[2][: 4096].float().median(0).values / 255.0).to(dev)  # the data's median frame, as the trainer's
    w_fg = model.cfg.w_foreground
    autocast = (torch.autocast("cuda", torch.bfloat16) if dev.type == "cuda" else contextlib.nullcontext())

    def held_out() -> dict:
        model.decoder.eval()
        with torch.no_grad():
            losses = [recon_loss(model.decoder, *(t[i:i + 64].to(dev) for t in hx[:3]), background, w_fg).item()
                      for i in range(0, len(hx[0]), 64)]
            out = {"recon": float(np.mean(losses))}
            if model.decoder.frame is not None:  # how far the slots' frames sit from the block (0 = on it)
                out["frame_pose"] = float(np.mean([frame_pose_loss(model.decoder, hx[0][i:i + 64].to(dev),
                                                                   hx[3][i:i + 64].to(dev)).item()
                                                   for i in range(0, len(hx[0]), 64)]))
        return out

    before = {**held_out(), **evaluate(model, val, args.eval_frames)}
    if args.slot_frames:
        with_slot_frames(model)
    model.decoder.requires_grad_(True)

    def loss_of(i):
        slots, alive, frames, poses = (t[i].to(dev, non_blocking=True) for t in x)
        with autocast:
            loss = recon_loss(model.decoder, slots, alive, frames, background, w_fg)
        if args.frame_pose_weight > 0:
            loss = loss + args.frame_pose_weight * frame_pose_loss(model.decoder, slots, poses)
        return loss

    on_step, history, bar = evaluated_progress(model.decoder, args.steps, args.eval_every, held_out, "decoder fit",
                                               lambda h, loss: {"loss": f"{loss:.5f}", "held_out": f"{h['recon']:.5f}"})
    fit_minibatches(model.decoder, len(x[0]), args.batch, loss_of, args.steps, args.lr, on_step=on_step)
    bar.close()
    model.decoder.requires_grad_(False)
    after = {**held_out(), **evaluate(model, val, args.eval_frames)}
    model = model.cpu()
    save_refit(ck, model, ("decoder",), args, "decoder_fit", t0, windows=args.starts, batch=args.batch, lr=args.lr,
               slot_frames=model.cfg.dec_slot_frames, frame_pose_weight=args.frame_pose_weight,
               held_out_before=before, held_out_after=after, history=history,
               date=time.strftime("%Y-%m-%d"))
    for name, e in (("before", before), ("after", after)):
        print(f"held out {name}: recon {e['recon']:.5f}, FG-ARI {e['fg_ari']:.3f} (median {e['fg_ari_median']:.3f}), "
              f"{e['alive_slots_mean']:.2f} alive")
    print(f"wrote {args.out} in {time.time() - t0:.0f}s")


if __name__ == "__main__":
    main()
