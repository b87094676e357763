"""Distil the world model's broadcast decoder into the fast frame decoder (hclsm.world_model.frame_decoder).

    python -m hclsm.training.fit_frame_decoder --data data/fd_train --val-data data/val20 --out checkpoints/frame_decoder.pt

Examples are slot sets the dream env renders: each episode's posterior slots (`encode_sequence` over the whole
episode), and imagined ones, rolled by `model.rollout` under the recorded actions for --horizon steps from
one-frame contexts every --start-every frames (the dream env's default reset), every second step kept. The target
of each is the broadcast decoder's image of it (what `model.render` draws), so the fast decoder is a copy of the
model's own rendering, not a second model of the frames. The loss is the squared error with the pixels that
differ from the data's median frame weighted (1 + w_foreground), as the world model's reconstruction loss.

Held out (--val-data): the fast decoder's error against the broadcast decoder's images (all pixels and the
foreground), and both decoders' error against the real frames on posterior slots. They go into the file's `fit`
record with the world model's fingerprint (the env uses the file only with that model), a PNG of them along
training beside the file, and a PNG of held-out frames: real, broadcast decoder, fast decoder. Nothing is
written unless training finishes (temp file + rename).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from hclsm.training.minibatch_fit import (
    check_at_least_one,
    evaluated_progress,
    fit_minibatches,
    fit_parser,
    fit_record,
    plot_history,
    train_and_val,
)
from hclsm.world_model.decoder import to_uint8
from hclsm.world_model.frame_decoder import FrameDecoder, FrameDecoderConfig, save_frame_decoder
from hclsm.world_model.losses import foreground_weights, weighted_mse

LAYOUTS = {"v1": {}, "lite": {"slot_kernel": 1, "subpixel_out": True},  # FrameDecoderConfig fields
           "patch": {"slot_kernel": 1, "subpixel_out": True, "subpixel_scale": 4}}


@torch.no_grad()
def slot_sets(model, clips, horizon: int = 40, start_every: int = 20, batch: int = 64, progress: bool = False) -> dict:
    """The slot sets of `clips` the dream env would render, and what the broadcast decoder draws of them:
    {"slots": (F, N, d), "alive": (F, N), "target": (F, 3, 96, 96) uint8, "real": (P, 3, 96, 96) uint8}: first every
    episode's posterior sets, whose real frames are "real", then the imagined ones, which have none.
    progress: a bar over the episodes (about 10 s each for the small preset on this project's CPU)."""
    from tqdm import tqdm

    def drawn(s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return torch.cat([to_uint8(model.decoder(s[i:i + batch], a[i:i + batch])[0]) for i in range(0, len(s), batch)])

    posterior, imagined, real = [], [], []  # lists of (slots, alive, target)
    for e in tqdm(clips.episodes, desc=f"slot sets of {clips.root.name}", unit="episode", disable=not progress):
        ep = clips.episode(int(e))
        frames = torch.from_numpy(np.array(ep["frames"])).permute(0, 3, 1, 2)  # (L, 3, 96, 96) uint8
        acts = model.normalizer.normalize(torch.tensor(ep["action"], dtype=torch.float64)).float()
        enc = model.encode_sequence(model._frames(frames[None]), acts[None, :-1], need_state=False)
        s, a = enc["slots"][0], torch.sigmoid(enc["alive_logits"][0].float())
        posterior.append((s, a, drawn(s, a)))
        real.append(frames)
        starts = list(range(0, len(frames) - horizon, start_every))
        if starts:
            state = model.observe(frames[starts][:, None])
            traj = model.rollout(state, torch.stack([acts[t:t + horizon] for t in starts]))  # (S, horizon, ...)
            s, a = traj.slots[:, 1::2].flatten(0, 1), traj.alive[:, 1::2].flatten(0, 1)
            imagined.append((s, a, drawn(s, a)))
    sets = posterior + imagined
    return {"slots": torch.cat([x[0] for x in sets]), "alive": torch.cat([x[1] for x in sets]),
            "target": torch.cat([x[2] for x in sets]), "real": torch.cat(real)}


def example_loss(decoder: FrameDecoder, data: dict, idx: torch.Tensor, background: torch.Tensor,
                 w_fg: float) -> torch.Tensor:
    """Foreground-weighted squared error of the decoder's images of examples idx against their targets."""
    target = data["target"][idx].float() / 255.0
    w = foreground_weights(target[:, None], w_fg, background)[:, 0]
    return weighted_mse(decoder(data["slots"][idx], data["alive"][idx]), target, w).mean()


@torch.no_grad()
def decoder_errors(decoder: FrameDecoder, data: dict, background: torch.Tensor, batch: int = 256) -> dict:
    """Held-out mean squared errors (uint8 images as [0, 1]): the fast decoder against the broadcast decoder over
    all examples (`mse`, and `mse_fg` over the foreground pixels of the targets), and on the posterior examples
    both decoders against the real frames (`real_mse_fast`, `real_mse_broadcast`)."""
    out = torch.cat([to_uint8(decoder(data["slots"][i:i + batch], data["alive"][i:i + batch]))
                     for i in range(0, len(data["slots"]), batch)]).float() / 255.0
    target = data["target"].float() / 255.0
    fg = (foreground_weights(target[:, None], 1.0, background)[:, 0] > 1.0).expand_as(target)  # the loss's foreground
    err = (out - target) ** 2
    P = len(data["real"])
    real = data["real"].float() / 255.0
    return {"mse": err.mean().item(), "mse_fg": err[fg].mean().item(),
            "real_mse_fast": ((out[:P] - real) ** 2).mean().item(),
            "real_mse_broadcast": ((target[:P] - real) ** 2).mean().item()}


def plot_examples(path: Path, decoder: FrameDecoder, data: dict, n: int = 6) -> None:
    """A PNG of n held-out posterior examples, one column each: real frame, broadcast decoder, fast decoder."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idx = torch.linspace(0, len(data["real"]) - 1, n).long()
    with torch.no_grad():
        fast = to_uint8(decoder(data["slots"][idx], data["alive"][idx]))
    rows = [("real frame", data["real"][idx]), ("broadcast decoder", data["target"][idx]), ("frame decoder", fast)]
    fig, axes = plt.subplots(3, n, figsize=(1.6 * n, 5.2))
    for r, (label, imgs) in enumerate(rows):
        for c in range(n):
            axes[r, c].imshow(imgs[c].permute(1, 2, 0).numpy())
            axes[r, c].set_xticks([])
            axes[r, c].set_yticks([])
        axes[r, 0].set_ylabel(label, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> dict:
    from hclsm.data.clips import DatasetError
    from hclsm.training.checkpoint import CheckpointError, load_model, slot_space_fingerprint

    p = fit_parser(__doc__.split("\n\n")[0], "checkpoints/frame_decoder.pt", batch=32, lr=2e-3)
    p.add_argument("--checkpoint", default=None, help="the world model whose decoder is copied (default: the shipped)")
    p.add_argument("--horizon", type=int, default=40, help="imagined steps from each one-frame context (default 40)")
    p.add_argument("--start-every", type=int, default=20, help="frames between imagined rollouts' starts (default 20)")
    p.add_argument("--layout", choices=tuple(LAYOUTS), default="patch",
                   help="patch (default, shipped since session 30): the lite layout without its 48 x 48 stage, x4 "
                        "sub-pixel colours from 24 x 24, 0.64x lite's CPU time; lite (session 25): pointwise per-slot "
                        "stage and a x2 sub-pixel last layer; v1: the session-22 layout (3x3 per-slot convolution, "
                        "transposed last layer)")
    args = p.parse_args(argv)
    check_at_least_one(args, "steps", "batch", "eval_every", "horizon", "start_every")
    t0 = time.time()
    try:
        model = load_model(args.checkpoint, "cpu")
        train_clips, val_clips = train_and_val(args)
    except (DatasetError, CheckpointError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    parts = [slot_sets(model, c, args.horizon, args.start_every, progress=True) for c in train_clips]
    train = {k: torch.cat([d[k] for d in parts]) for k in parts[0]}
    val = slot_sets(model, val_clips[0], args.horizon, args.start_every, progress=True)
    background = train_clips[0].median_frame().float() / 255.0
    torch.manual_seed(args.seed)
    decoder = FrameDecoder(FrameDecoderConfig(d_slot=model.cfg.d_slot, **LAYOUTS[args.layout]))
    on_step, history, bar = evaluated_progress(
        decoder, args.steps, args.eval_every, lambda: decoder_errors(decoder, val, background), "fit_frame_decoder",
        lambda h, loss: {"loss": f"{loss:.5f}", "mse": f"{h['mse']:.5f}", "fg": f"{h['mse_fg']:.4f}"})
    fit_minibatches(decoder, len(train["slots"]),
                    args.batch, lambda i: example_loss(decoder, train, i, background, model.cfg.w_foreground),
                    args.steps, args.lr, args.seed, on_step)
    bar.close()
    record = fit_record(args, history, t0, checkpoint=str(args.checkpoint or "shipped"),
                        teacher_fingerprint=slot_space_fingerprint(model), train_examples=len(train["slots"]),
                        val_examples=len(val["slots"]), horizon=args.horizon, start_every=args.start_every)
    out = Path(args.out)
    save_frame_decoder(decoder, out, record)
    plot_history(out.with_suffix(".png"), history,
                 [("mse", "vs broadcast decoder, all pixels", "-o", None),
                  ("mse_fg", "vs broadcast decoder, foreground", "-o", None),
                  ("real_mse_fast", "vs real frames", "-o", "real_mse_broadcast")],
                 "frame decoder, held-out slot sets", "mean squared error", baseline_label="broadcast decoder")
    plot_examples(out.with_name(out.stem + "_examples.png"), decoder, val)
    h = history[-1]
    print(f"held-out ({len(val['slots'])} slot sets): MSE {h['mse']:.5f} against the broadcast decoder "
          f"(foreground {h['mse_fg']:.4f}); against real frames {h['real_mse_fast']:.5f} (broadcast decoder "
          f"{h['real_mse_broadcast']:.5f}); wrote {out} in {time.time() - t0:.0f} s")
    return record


if __name__ == "__main__":
    main()
