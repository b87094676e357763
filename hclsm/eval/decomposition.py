"""Decomposition quality: FG-ARI and mBO of the decoder's alpha masks against the simulator's object masks.

    python -m hclsm.eval.decomposition --data DIR [--checkpoint PATH] [--frames 200] [--slot-iters N]
        [--masks alpha|attention] [--tracked T] [--figure PNG]

Ground truth comes from `hclsm.envs.pusht_sim.object_masks` (background, goal, block, agent) of
each frame's exact simulator state, so the dataset needs observation.environment_state. Beside the means it
reports the median FG-ARI, the frames below 0.5, and in how many frames two objects share a slot (each
object's slot: the one most of its pixels go to), which is what pulls the mean down: a merged pair of
objects scores near 0 on those frames. --masks attention scores slot attention's own maps over the ViT's patch
tokens instead (each pixel labelled by the slot that attends most to its patch): whether the encoder's slots bind
to objects, or only the decoder's masks separate them. Frames are encoded one at a time by default; --tracked T
scores every frame of windows of T frames as `observe` tracks them (the slots the planners start from).
"""

from __future__ import annotations

import argparse
import itertools
import json

import numpy as np
import torch
import torch.nn.functional as F

MASKS = ("alpha", "attention")


def ari(true: np.ndarray, pred: np.ndarray) -> float:
    """Adjusted Rand index of two labelings of the same pixels (1-D int arrays)."""
    if true.size < 2:
        return float("nan")
    _, t = np.unique(true, return_inverse=True)
    _, p = np.unique(pred, return_inverse=True)
    table = np.zeros((t.max() + 1, p.max() + 1), dtype=np.int64)
    np.add.at(table, (t, p), 1)

    def comb2(x):
        return (x * (x - 1) / 2.0).sum()

    s_ij, s_a, s_b = comb2(table), comb2(table.sum(1)), comb2(table.sum(0))
    total = comb2(np.array([true.size]))
    expected = s_a * s_b / total
    maximum = (s_a + s_b) / 2.0
    if maximum == expected:  # a single cluster on both sides
        return 1.0
    return float((s_ij - expected) / (maximum - expected))


def mean_best_overlap(true: np.ndarray, pred: np.ndarray, labels) -> float:
    """Mean over ground-truth objects of the best IoU with any predicted segment."""
    ious = []
    for lab in labels:
        t = true == lab
        if not t.any():
            continue
        best = max(((t & (pred == k)).sum() / (t | (pred == k)).sum() for k in np.unique(pred)), default=0.0)
        ious.append(best)
    return float(np.mean(ious)) if ious else float("nan")


def shared_slots(true: np.ndarray, pred: np.ndarray, labels: dict) -> list[str]:
    """The pairs of objects ("a+b", names from `labels`: {label: name}, in that order) whose majority segment in
    `pred` is the same one; objects absent from `true` are left out."""
    major = {}
    for lab, name in labels.items():
        seg = pred[true == lab]
        if seg.size:
            vals, counts = np.unique(seg, return_counts=True)
            major[name] = vals[counts.argmax()]
    return [f"{a}+{b}" for a, b in itertools.combinations(major, 2) if major[a] == major[b]]


def labels_of(model, slots: torch.Tensor, alive: torch.Tensor, attn: torch.Tensor, size: tuple[int, int],
              masks: str) -> torch.Tensor:
    """One frame's slots (1, N, d), alive probabilities (1, N) and slot attention's weights (N, M) -> each pixel's
    slot (H, W). masks="alpha": the decoder's alpha masks over the alive slots; "attention": slot attention's
    weights over the M = side x side patch tokens, each patch's slot upsampled to its pixels."""
    if masks == "alpha":
        return model.decoder(slots, alive)[1][0].argmax(0)
    side = model.cfg.image_size // model.cfg.patch
    return F.interpolate(attn.reshape(1, -1, side, side).float(), size=size, mode="nearest")[0].argmax(0)


@torch.no_grad()
def slot_labels(model, frame: torch.Tensor, masks: str = "alpha") -> tuple[np.ndarray, torch.Tensor]:
    """One frame (1, 1, 3, H, W) uint8 -> (each pixel's slot (H*W,), alive probabilities (N,)), by `labels_of`."""
    enc = model.encode_sequence(model._frames(frame), None)
    slots, alive = enc["slots"][:, -1], torch.sigmoid(enc["alive_logits"][:, -1].float())
    labels = labels_of(model, slots, alive, enc["attn"][0, -1], tuple(frame.shape[-2:]), masks)
    return labels.cpu().numpy().ravel(), alive[0]


def patch_majority(gt: np.ndarray, side: int, background: int) -> np.ndarray:
    """(H, W) labels -> each pixel labelled by its patch's most common object label (background only in a patch
    without objects), on a side x side patch grid: a labelling by patches of the object pixels that FG-ARI scores,
    and so about the best --masks attention can score."""
    H, W = gt.shape
    ph, pw = H // side, W // side
    patches = gt.reshape(side, ph, side, pw).transpose(0, 2, 1, 3).reshape(side * side, ph * pw)
    counts = np.stack([np.bincount(p, minlength=gt.max() + 1) for p in patches])
    objects = counts.copy()
    objects[:, background] = 0
    major = np.where(objects.sum(1) > 0, objects.argmax(1), background).reshape(side, side)
    return np.repeat(np.repeat(major, ph, 0), pw, 1)


def scored_frames(model, clips, frames: int, seed: int, masks: str, tracked: int):
    """-> (each pixel's slot (H*W,), alive probabilities (N,), simulator state (10,)) of `frames` frames: single
    frames drawn at random (`tracked` 0), or every frame of frames // tracked windows of `tracked` frames, each
    window encoded as observe tracks it (slots carried from frame to frame under the recorded actions)."""
    dev = next(model.parameters()).device
    states = clips.arrays["env_state"]
    if not tracked:
        rng = np.random.default_rng(seed)
        for r in rng.choice(len(states), size=min(frames, len(states)), replace=False):
            f = torch.from_numpy(np.array(clips.frames[r])).permute(2, 0, 1)[None, None].to(dev)  # a writable copy
            yield (*slot_labels(model, f, masks), states[r])
        return
    from hclsm.training.fit_heads import pick_windows, window_batches

    for eps, f, a in window_batches(model, clips, pick_windows(clips, tracked, max(1, frames // tracked), seed),
                                    tracked, tracked, 8):
        enc = model.encode_sequence(model._frames(f.to(dev)), a.to(dev))
        for b, (ep, s) in enumerate(eps):
            for t in range(tracked):
                slots, alive = enc["slots"][b:b + 1, t], torch.sigmoid(enc["alive_logits"][b:b + 1, t].float())
                labels = labels_of(model, slots, alive, enc["attn"][b, t], tuple(f.shape[-2:]), masks)
                yield labels.cpu().numpy().ravel(), alive[0], ep["env_state"][s + t]


@torch.no_grad()
def evaluate(model, clips, frames: int = 200, seed: int = 0, masks: str = "alpha", tracked: int = 0) -> dict:
    from hclsm.envs import pusht_sim

    if masks not in MASKS:
        raise ValueError(f"masks={masks!r}: use one of {MASKS}")
    if tracked < 0:
        raise ValueError(f"tracked={tracked}: the window length must be >= 0 (0: single frames)")
    if not clips.has_env_state:
        raise ValueError("decomposition needs observation.environment_state (ground-truth masks)")
    aris, mbos, alive_counts, merged, by_patch = [], [], [], [], []
    names = {pusht_sim.GOAL: "goal", pusht_sim.BLOCK: "block", pusht_sim.AGENT: "agent"}
    shared = {f"{a}+{b}": 0 for a, b in itertools.combinations(names.values(), 2)}
    side = model.cfg.image_size // model.cfg.patch  # the patch grid, for the true labels by patch
    n = 0
    for pred, alive, state in scored_frames(model, clips, frames, seed, masks, tracked):
        n += 1
        gt_image = pusht_sim.object_masks(state)  # (H, W)
        gt = gt_image.ravel()
        fg = gt != pusht_sim.BACKGROUND
        aris.append(ari(gt[fg], pred[fg]))
        if masks == "attention":
            by_patch.append(ari(gt[fg], patch_majority(gt_image, side, pusht_sim.BACKGROUND).ravel()[fg]))
        mbos.append(mean_best_overlap(gt, pred, tuple(names)))
        pairs = shared_slots(gt, pred, names)
        for pair in pairs:
            shared[pair] += 1
        merged.append(bool(pairs))
        alive_counts.append(int((alive > model.cfg.alive_threshold).sum()))
    aris, merged = np.array(aris), np.array(merged)
    return {"frames": n, "tracked": tracked,
            "fg_ari": float(np.nanmean(aris)), "fg_ari_median": float(np.nanmedian(aris)),
            "frames_fg_ari_below_0.5": int((aris < 0.5).sum()), "frames_sharing_a_slot": shared,
            "frames_not_sharing": int((~merged).sum()),
            # what the mean would be without the merges: NaN when every frame has one
            "fg_ari_frames_not_sharing": float(np.nanmean(aris[~merged])) if (~merged).any() else float("nan"),
            "mbo": float(np.nanmean(mbos)),
            "alive_slots_mean": float(np.mean(alive_counts)), "n_slots": model.cfg.n_slots,
            "true_regions": 4, "true_objects": 3, "masks": masks,
            **({"fg_ari_true_labels_by_patch": float(np.nanmean(by_patch))} if by_patch else {})}


@torch.no_grad()
def plot_slot_masks(model, frames: torch.Tensor, path) -> None:
    """frames (K, 3, H, W) uint8, each encoded alone -> a PNG at `path` with one row per frame: the frame, the
    decoder's reconstruction and every slot's alpha mask, titled with its alive probability."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st = model.observe(frames[:, None].to(next(model.parameters()).device))
    img, masks, _ = model.decoder(st.slots, st.alive)
    K, N = masks.shape[:2]
    fig, axes = plt.subplots(K, N + 2, figsize=(2 * (N + 2), 2.3 * K), squeeze=False)
    for k in range(K):
        axes[k, 0].imshow(frames[k].permute(1, 2, 0).cpu().numpy())
        axes[k, 1].imshow(img[k].permute(1, 2, 0).clamp(0, 1).cpu().numpy())
        for n in range(N):
            axes[k, n + 2].imshow(masks[k, n].cpu().numpy(), vmin=0, vmax=1, cmap="viridis")
            axes[k, n + 2].set_title(f"slot {n} p={float(st.alive[k, n]):.2f}", fontsize=8)
    axes[0, 0].set_title("frame")
    axes[0, 1].set_title("recon")
    for ax in axes.flat:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> None:
    from hclsm.data.clips import PushTClips
    from hclsm.training.checkpoint import load_model

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--slot-iters", type=int, default=None,
                   help="slot-attention iterations on each frame (default: the checkpoint's slot_iters); "
                        "more than it was trained with tells whether a poor decomposition is unconverged attention")
    p.add_argument("--masks", choices=MASKS, default="alpha",
                   help="what is scored: the decoder's alpha masks (default) or slot attention's maps over patches")
    p.add_argument("--tracked", type=int, default=0, metavar="T",
                   help="score every frame of windows of T frames as observe tracks them (slots carried over under "
                        "the recorded actions, as the planners see them) instead of single frames encoded alone "
                        "(0, the default and the number reported since session 26)")
    p.add_argument("--figure", metavar="PNG", help="also draw 4 of the frames' alpha masks (frame, reconstruction, each "
                                                   "slot's mask and alive probability) into this PNG")
    args = p.parse_args(argv)
    if args.slot_iters is not None and args.slot_iters < 1:
        p.error(f"--slot-iters must be >= 1, got {args.slot_iters}")
    model = load_model(args.checkpoint, args.device)
    if args.slot_iters is not None:
        model.cfg.slot_iters = args.slot_iters
    clips = PushTClips.open(args.data)
    if args.tracked < 0:
        p.error(f"--tracked {args.tracked}: must be >= 0")
    res = evaluate(model, clips, args.frames, args.seed, args.masks, args.tracked)
    if args.figure:
        rows = np.random.default_rng(args.seed).choice(len(clips.arrays["env_state"]), size=4, replace=False)
        plot_slot_masks(model, torch.stack([torch.from_numpy(np.array(clips.frames[r])).permute(2, 0, 1)
                                            for r in rows]), args.figure)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
