"""Generation throughput vs the raw simulator, and clip-loading throughput from the frame cache.

    python benchmarks/data_throughput.py [--episodes 24] [--workers 1 2] [--out benchmarks/results]

In one run: gym_pusht's own pixel-observation step rate in one process (same policies, no
writing), then `hclsm.data.generate` end to end (simulate + encode + write + aggregate) at
each worker count, as frames/s and frames/s per worker; then clips/s at T=16 read from the
decoded uint8 cache (random clips, batches of 64, one process).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from hclsm.data import generate as gen  # noqa: E402
from hclsm.data.clips import PushTClips  # noqa: E402


def raw_sim_rate(episodes: int, episode_len: int) -> float:
    seqs = np.random.SeedSequence(99).spawn(episodes)
    mix = gen.parse_mix("explore=0.4,pusher=0.45,random=0.15")
    t0, n = time.perf_counter(), 0
    for i in range(episodes):
        n += len(gen.rollout((i, seqs[i], episode_len, mix))["action"])
    return n / (time.perf_counter() - t0)


def clip_rate(root: Path, clip_len: int = 16, batch: int = 64, n: int = 8192) -> float:
    clips = PushTClips.open(root, clip_len=clip_len)
    idx = np.random.default_rng(0).integers(0, len(clips), n)
    clips.get_batch(idx[:batch])  # warm the page cache
    t0 = time.perf_counter()
    for i in range(0, n, batch):
        clips.get_batch(idx[i:i + batch])
    return n / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=24)
    p.add_argument("--episode-len", type=int, default=200)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--out", default=None)
    args = p.parse_args()
    raw = raw_sim_rate(max(4, args.episodes // 4), args.episode_len)
    rows, result = [], {"raw_sim_frames_per_s": raw, "generate": []}
    with tempfile.TemporaryDirectory() as tmp:
        for w in args.workers:
            root = Path(tmp) / f"w{w}"
            r = gen.generate(root, args.episodes, seed=0, workers=w, episode_len=args.episode_len, progress=False)
            per_worker = r["frames_per_s"] / w
            result["generate"].append({"workers": w, "frames": r["frames"], "frames_per_s": r["frames_per_s"],
                                       "frames_per_s_per_worker": per_worker, "ratio_to_raw": per_worker / raw})
            rows.append(f"| generate, {w} worker(s) | {r['frames_per_s']:.0f} frames/s | {per_worker:.0f} /worker "
                        f"| {per_worker / raw:.0%} of raw |")
        cr = clip_rate(Path(tmp) / f"w{args.workers[0]}")
    result["clips_per_s_T16"] = cr
    md = "\n".join([
        "| measurement | value | | |", "|---|---|---|---|",
        f"| raw gym_pusht pixel steps, 1 process | {raw:.0f} frames/s | | |", *rows,
        f"| clip loading from cache, T=16, batch 64 | {cr:.0f} clips/s | | target >= 2,000 |",
    ])
    write_result("data_throughput", result, md, args.out)


if __name__ == "__main__":
    main()
