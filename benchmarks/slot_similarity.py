"""Do a checkpoint's slots stay distinct along a clip? Slot similarity per frame, tracked vs from scratch.

    python benchmarks/slot_similarity.py --data data/val20 --checkpoints A.pt B.pt ... [--clips 16] [--clip-len 8]

For held-out clips, the squared cosine similarity between alive slots (the diversity term of the
training loss: 0 = orthogonal slots, 1 = copies of one vector), per frame of `encode_sequence`, where
frame 0 starts from the learned slot init and every later frame from the tracking start
(`track_init`), and once more with every frame encoded from the learned init (no tracking). A model
whose tracked frames are far more similar than its untracked ones collapses its slots through tracking.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from hclsm.data.clips import PushTClips  # noqa: E402
from hclsm.training.checkpoint import load_model  # noqa: E402
from hclsm.world_model.losses import diversity  # noqa: E402


@torch.no_grad()
def similarity(model, frames: torch.Tensor, actions: torch.Tensor) -> tuple[list[float], float]:
    """frames (B, T, 3, 96, 96) in [0, 1], actions (B, T-1, 2) -> (similarity per tracked frame (T,),
    similarity with every frame encoded from the learned init)."""
    enc = model.encode_sequence(frames, actions)
    alive = torch.sigmoid(enc["alive_logits"].float())
    tracked = [diversity(enc["slots"][:, t:t + 1], alive[:, t:t + 1]).item() for t in range(frames.shape[1])]
    tokens = enc["tokens"].flatten(0, 1)
    slots, _ = model.slot_attention(tokens, model.slot_attention.initial(tokens.shape[0]), model.cfg.slot_iters)
    return tracked, diversity(slots[:, None], model.alive_probs(slots)[:, None]).item()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="held-out LeRobot dataset")
    p.add_argument("--checkpoints", nargs="+", required=True)
    p.add_argument("--clips", type=int, default=16, help="clips spread evenly over the dataset")
    p.add_argument("--clip-len", type=int, default=8)
    p.add_argument("--out", default=None, help="results folder (default benchmarks/results)")
    args = p.parse_args()
    if args.clips < 1 or args.clip_len < 2:
        raise SystemExit(f"error: need --clips >= 1 and --clip-len >= 2, got {args.clips} and {args.clip_len}")
    torch.manual_seed(0)
    val = PushTClips.open(args.data, clip_len=args.clip_len)
    items = [val[int(i)] for i in np.linspace(0, len(val) - 1, args.clips).astype(int)]
    frames = torch.stack([x["frames"] for x in items]).float() / 255
    actions = torch.stack([x["actions"] for x in items]).float()[:, :-1]
    rows = []
    for ck in args.checkpoints:
        model = load_model(ck).float().eval()
        tracked, scratch = similarity(model, frames, actions)
        rows.append({"checkpoint": ck, "track_init": model.cfg.track_init, "tracked": tracked, "untracked": scratch})
    md = [f"Slot similarity (squared cosine between alive slots) on {args.clips} clips of {args.clip_len} frames "
          f"of {args.data}", "", "| checkpoint | tracking starts from | frame 0 | frame 1 | last frame | "
          "every frame untracked |", "|---|---|---|---|---|---|"]
    md += [f"| {r['checkpoint']} | {r['track_init']} | {r['tracked'][0]:.2f} | {r['tracked'][1]:.2f} | "
           f"{r['tracked'][-1]:.2f} | {r['untracked']:.2f} |" for r in rows]
    write_result("slot_similarity", {"data": args.data, "clips": args.clips, "clip_len": args.clip_len, "rows": rows},
                 "\n".join(md), Path(args.out) if args.out else None)


if __name__ == "__main__":
    main()
