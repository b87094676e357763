"""P2 over many seeds on all cores: agents/plan_pusht.py in parallel processes, one merged results table.

    python benchmarks/p2_seeds.py --seeds 1000 --episodes 20 --workers 2 --out runs/p2_default
    python benchmarks/p2_seeds.py --episodes 40 --workers 16 --out $OUT/margin97 -- --success-coverage 0.97

    python benchmarks/p2_seeds.py --seeds 5000 --episodes 100 --workers 2 --out runs/rec --record
    python benchmarks/p2_seeds.py --out runs/p2_50 --merge runs/a/results.json runs/b/results.json  # no run

Seeds seeds .. seeds + episodes - 1 are split into `workers` consecutive ranges; each range is one
`plan_pusht.py --protocol p2 --no-video --device cpu` process with one thread (P2's planner is thousands of
small ops: one thread per process is the fastest use of a core, agents/plan_pusht.py). Options after `--` go
to every process. Each process writes its own results under OUT/part_<first seed>; this script then writes
OUT/results.json (every episode in seed order, the summary of protocols.summarize) and prints the summary.
A range that fails is reported and left out of the summary, which says how many episodes it holds.
`--merge` runs nothing: it writes OUT/results.json from earlier results (of this script or of plan_pusht) on
disjoint seeds, e.g. two ranges run at different times; each episode plays the same whatever ran beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hclsm.eval import protocols  # noqa: E402


def ranges(first: int, n: int, workers: int) -> list[tuple[int, int]]:
    """[(first seed, episodes)] of `workers` consecutive ranges covering first .. first + n - 1, sizes within 1."""
    k = max(1, min(workers, n))
    sizes = [n // k + (i < n % k) for i in range(k)]
    starts = [first + sum(sizes[:i]) for i in range(k)]
    return list(zip(starts, sizes, strict=True))


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=1000, help="first reset seed (P2: 1000)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--out", required=True)
    p.add_argument("--record", action="store_true",
                   help="each process also records its episodes (plan_pusht --record) in OUT/part_<seed>/recorded, "
                        "a states-only dataset the dynamics fits read")
    p.add_argument("--record-npz", action="store_true",
                   help="as --record, but into OUT/part_<seed>/recorded.npz, without lerobot's writer (for a "
                        "machine without PyAV); python -m hclsm.data.record OUT/part_*/recorded.npz --out DIR "
                        "joins them into one dataset")
    p.add_argument("--merge", nargs="+", metavar="RESULTS_JSON", default=None,
                   help="run nothing: merge these results.json files (disjoint seeds) into OUT/results.json")
    p.add_argument("rest", nargs="*", help="after --: more agents/plan_pusht.py options")
    args = p.parse_args(argv)
    if args.merge:
        return merge(args.merge, Path(args.out))
    if args.episodes < 1 or args.workers < 1:
        p.error(f"--episodes and --workers must be >= 1; got {args.episodes} and {args.workers}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    procs = []
    for first, n in ranges(args.seeds, args.episodes, args.workers):
        part = out / f"part_{first}"
        cmd = [sys.executable, str(ROOT / "agents" / "plan_pusht.py"), "--protocol", "p2", "--seeds", str(first),
               "--episodes", str(n), "--no-video", "--device", "cpu", "--out", str(part), *args.rest]
        if args.record or args.record_npz:
            cmd += ["--record", str(part / ("recorded.npz" if args.record_npz else "recorded"))]
        log = open(out / f"part_{first}.log", "w")  # noqa: SIM115 (closed below, after the process ends)
        procs.append((first, part, log, subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)))
    episodes, failed = [], []
    for first, part, log, proc in procs:
        rc = proc.wait()
        log.close()
        found = sorted(part.glob("p2_*/results.json"))
        if rc != 0 or not found:
            failed.append(first)
            print(f"seeds from {first}: exit {rc}; see {out / f'part_{first}.log'}", file=sys.stderr)
            continue
        for e in json.loads(found[0].read_text())["episodes"]:  # its extra holds its seed; index: its place here
            episodes.append(e | {"index": len(episodes)})
    if not episodes:
        raise SystemExit(f"no range finished; logs in {out}")
    return write(out, episodes, {"seeds": [args.seeds, args.seeds + args.episodes - 1], "workers": len(procs),
                                 "failed_ranges": failed, "plan_pusht_options": args.rest}, " ".join(args.rest))


def write(out: Path, episodes: list[dict], extra: dict, label: str) -> dict:
    """OUT/results.json from episode dicts (results.json's), with protocols.summarize's summary plus `extra`;
    prints the one-line summary."""
    results = [protocols.EpisodeResult(**e) for e in episodes]
    summary = protocols.summarize(results, "p2") | extra
    (out / "results.json").write_text(json.dumps({"summary": summary, "episodes": episodes}, indent=1, default=float))
    plot_solved(out / "solved.png", results, f"P2 seeds {summary['seeds'][0]}-{summary['seeds'][1]} {label}")
    lo, hi = summary["success_ci95"]
    lat = summary["latency_mean_s"]
    first, last = summary["seeds"]
    print(f"P2 seeds {first}-{last} {label}: "
          f"{sum(r.success for r in results)}/{len(results)} = {summary['success_rate']:.2f} ({lo:.2f}-{hi:.2f}), "
          f"avg max reward {summary['avg_max_reward']:.3f}, replan {'-' if lat is None else f'{lat * 1e3:.0f} ms'}; "
          f"wrote {out / 'results.json'}")
    return summary


def merge(files: list[str], out: Path) -> dict:
    """Episodes of several results.json files on disjoint seeds -> OUT/results.json, in seed order."""
    episodes, seen = [], {}
    for f in files:
        path = Path(f)
        if not path.is_file():
            raise SystemExit(f"error: --merge {f}: no such file (a results.json of this script or plan_pusht)")
        for e in json.loads(path.read_text())["episodes"]:
            seed = e.get("extra", {}).get("seed")
            if seed is None:
                raise SystemExit(f"error: an episode of {f} has no reset seed in its extra; not a P2 result")
            if seed in seen:
                raise SystemExit(f"error: seed {seed} is in both {seen[seed]} and {f}; merge disjoint seed ranges")
            seen[seed] = f
            episodes.append(e)
    episodes.sort(key=lambda e: e["extra"]["seed"])
    episodes = [e | {"index": i} for i, e in enumerate(episodes)]
    out.mkdir(parents=True, exist_ok=True)
    seeds = [episodes[0]["extra"]["seed"], episodes[-1]["extra"]["seed"]]
    label = f"(merged from {len(files)} file{'s' if len(files) > 1 else ''})"
    return write(out, episodes, {"seeds": seeds, "merged_from": list(files)}, label)


def plot_solved(path: Path, results: list, title: str) -> None:
    """OUT/solved.png: the fraction of the episodes solved by each env step, and the episodes' median coverage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    steps = max(len(r.coverage) for r in results)
    solved = np.zeros(steps)
    cov = np.full((len(results), steps), np.nan)
    for i, r in enumerate(results):
        c = np.asarray(r.coverage, dtype=float)
        cov[i, :len(c)] = c
        if r.success:
            solved[len(c) - 1:] += 1.0 / len(results)  # a P2 episode ends at its first step past 0.95
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(np.arange(1, steps + 1), solved, lw=2, label=f"solved by step ({solved[-1]:.2f} at the end)")
    ax.plot(np.arange(1, steps + 1), np.nanmedian(cov, 0), lw=1, label="median coverage of the episodes still running")
    ax.axhline(0.95, color="k", ls="--", lw=0.8, label="success coverage (0.95)")
    ax.set_xlabel("env step")
    ax.set_ylim(0, 1)
    ax.set_title(title[:90], fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
