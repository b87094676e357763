"""Decomposition quality: FG-ARI and mBO of the decoder's alpha masks against the simulator's object masks.

    python -m hclsm.eval.decomposition --data DIR [--checkpoint PATH] [--frames 200] [--slot-iters N]

Ground truth comes from `hclsm.envs.pusht_sim.object_masks` (background, goal, block, agent) of
each frame's exact simulator state, so the dataset needs observation.environment_state. Beside the means it
reports the median FG-ARI, the frames below 0.5, and in how many frames two objects share a slot (each
object's slot: the one most of its pixels go to), which is what pulls the mean down: a merged pair of
objects scores near 0 on those frames.
"""

from __future__ import annotations

import argparse
import itertools
import json

import numpy as np
import torch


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


@torch.no_grad()
def evaluate(model, clips, frames: int = 200, seed: int = 0) -> dict:
    from hclsm.envs import pusht_sim

    if not clips.has_env_state:
        raise ValueError("decomposition needs observation.environment_state (ground-truth masks)")
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(clips.arrays["env_state"]), size=min(frames, len(clips.arrays["env_state"])), replace=False)
    aris, mbos, alive_counts, merged = [], [], [], []
    names = {pusht_sim.GOAL: "goal", pusht_sim.BLOCK: "block", pusht_sim.AGENT: "agent"}
    shared = {f"{a}+{b}": 0 for a, b in itertools.combinations(names.values(), 2)}
    dev = next(model.parameters()).device
    for r in rows:
        f = torch.from_numpy(np.array(clips.frames[r])).permute(2, 0, 1)[None, None].to(dev)  # a writable copy
        st = model.observe(f)
        _, masks, _ = model.decoder(st.slots, st.alive)
        pred = masks[0].argmax(0).cpu().numpy().ravel()
        gt = pusht_sim.object_masks(clips.arrays["env_state"][r]).ravel()
        fg = gt != pusht_sim.BACKGROUND
        aris.append(ari(gt[fg], pred[fg]))
        mbos.append(mean_best_overlap(gt, pred, tuple(names)))
        pairs = shared_slots(gt, pred, names)
        for pair in pairs:
            shared[pair] += 1
        merged.append(bool(pairs))
        alive_counts.append(int((st.alive[0] > model.cfg.alive_threshold).sum()))
    aris, merged = np.array(aris), np.array(merged)
    return {"frames": len(rows), "fg_ari": float(np.nanmean(aris)), "fg_ari_median": float(np.nanmedian(aris)),
            "frames_fg_ari_below_0.5": int((aris < 0.5).sum()), "frames_sharing_a_slot": shared,
            "frames_not_sharing": int((~merged).sum()),
            # what the mean would be without the merges: NaN when every frame has one
            "fg_ari_frames_not_sharing": float(np.nanmean(aris[~merged])) if (~merged).any() else float("nan"),
            "mbo": float(np.nanmean(mbos)),
            "alive_slots_mean": float(np.mean(alive_counts)), "n_slots": model.cfg.n_slots,
            "true_regions": 4, "true_objects": 3}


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
    args = p.parse_args(argv)
    if args.slot_iters is not None and args.slot_iters < 1:
        p.error(f"--slot-iters must be >= 1, got {args.slot_iters}")
    model = load_model(args.checkpoint, args.device)
    if args.slot_iters is not None:
        model.cfg.slot_iters = args.slot_iters
    res = evaluate(model, PushTClips.open(args.data), args.frames, args.seed)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
