"""P1 replan latency: the agent's time per replan over the first steps of a few P1 pairs, nothing else.

    python benchmarks/p1_replan_latency.py --pairs p1_pairs_val20.npz --threads 2                  # P1's defaults
    python benchmarks/p1_replan_latency.py --pairs p1_pairs_val20.npz --threads 1 -- --no-search-one-fit

Plays the first --steps env steps of pairs --indices (from `benchmarks/p1_exported_pairs.py export`) with the agent
`agents/plan_pusht.py` builds from the arguments after `--` (`--protocol p1` implied), and prints the mean and
95th percentile of its replans' latencies (`WorldModelMPC.latencies`: planning alone, no env step or render) with
torch using --threads threads. Success is not the point here (p1_exported_pairs.py run measures it); the issue's
target is a replan at P1's planner size (300 x 30, horizon 5) within 2 s on this 2-core CPU.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from agents import plan_pusht  # noqa: E402
from benchmarks.common import split_at_dashes, write_json  # noqa: E402
from benchmarks.p1_exported_pairs import load_pairs  # noqa: E402
from hclsm.envs import pusht_sim  # noqa: E402
from hclsm.eval import protocols  # noqa: E402


def replan_latencies(pairs_path: str, indices: list[int], steps: int, agent_args: list[str],
                     warmup: int = 0, profile: str | None = None) -> tuple[list[float], float]:
    """The latency (s) of every replan in the first `steps` env steps of each pair in `indices`, and the seconds
    of a warm-up before them: the first pair's first `warmup` steps, untimed. Why: on a GPU the first replans
    compile the block dynamics and record CUDA graphs (seconds, once per process). profile: afterwards play the
    first pair once more under torch.profiler and write its op table (by self time, device time on a GPU) there."""
    args = plan_pusht.make_parser().parse_args(["--protocol", "p1", "--no-video", *agent_args])
    agent, _ = plan_pusht.build_agent(args, torch.device(args.device))
    env = pusht_sim.make_env(max_episode_steps=None)
    env.reset(seed=0)

    def play(k: int, n: int) -> list[float]:  # pair k's first n steps -> the latencies of its replans
        obs = protocols.start_p1_pair(env, load_pairs(pairs_path, 1, k)[0], agent)
        for _ in range(n):
            obs, *_ = env.step(agent.act(obs, env))
        return list(agent.latencies)

    t0 = time.perf_counter()
    if warmup:
        play(indices[0], warmup)
    warm_s = time.perf_counter() - t0
    out = [t for k in indices for t in play(k, steps)]
    if profile:
        from torch.profiler import ProfilerActivity
        from torch.profiler import profile as profiler

        gpu = torch.cuda.is_available()
        with profiler(activities=[ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if gpu else [])) as prof:
            play(indices[0], steps)
        key = "self_cuda_time_total" if gpu else "self_cpu_time_total"
        Path(profile).parent.mkdir(parents=True, exist_ok=True)
        Path(profile).write_text(prof.key_averages().table(sort_by=key, row_limit=40, max_name_column_width=60))
    return out, warm_s


def main(argv=None) -> dict:
    argv, agent_args = split_at_dashes(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", required=True, help="the .npz of `benchmarks/p1_exported_pairs.py export`")
    p.add_argument("--indices", default="1,2,10", help="comma-separated pair indices (default 1,2,10)")
    p.add_argument("--steps", type=int, default=15,
                   help="env steps per pair (default 15: 3 replans at most with whole blocks, 8 at P1's default of a "
                        "replan every 2 steps)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--warmup", type=int, default=10,
                   help="untimed env steps of the first pair before the timed ones (default 10; 0: none)")
    p.add_argument("--out", default=None, help="also write the result as JSON here")
    p.add_argument("--profile", default=None, metavar="TXT",
                   help="also profile the first pair's steps once more (torch.profiler) and write the op table here")
    a = p.parse_args(argv)
    if a.steps < 1 or a.threads < 1 or a.warmup < 0:
        raise SystemExit(f"error: --steps and --threads must be >= 1 and --warmup >= 0, got {a.steps}, {a.threads} "
                         f"and {a.warmup}")
    if not Path(a.pairs).is_file():
        raise SystemExit(f"error: {a.pairs}: no such file; write it with benchmarks/p1_exported_pairs.py export")
    torch.set_num_threads(a.threads)
    lat, warm_s = replan_latencies(a.pairs, [int(i) for i in a.indices.split(",")], a.steps, agent_args, a.warmup, a.profile)
    res = {"replans": len(lat), "mean_s": float(np.mean(lat)), "median_s": float(np.median(lat)),
           "p95_s": float(np.percentile(lat, 95)), "warmup_steps": a.warmup, "warmup_s": warm_s,
           "threads": a.threads, "agent_args": agent_args, "indices": a.indices, "steps": a.steps,
           "device": torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu",
           "date": time.strftime("%Y-%m-%d")}
    print(f"{res['replans']} replans: mean {res['mean_s']:.3f} s, median {res['median_s']:.3f} s, p95 "
          f"{res['p95_s']:.3f} s ({a.threads} threads; warm-up {warm_s:.1f} s)")
    if a.out:
        write_json(a.out, res)
    return res


if __name__ == "__main__":
    main()
