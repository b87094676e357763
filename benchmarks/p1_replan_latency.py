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


def replan_latencies(pairs_path: str, indices: list[int], steps: int, agent_args: list[str]) -> list[float]:
    """The latency (s) of every replan in the first `steps` env steps of each pair in `indices`."""
    args = plan_pusht.make_parser().parse_args(["--protocol", "p1", "--no-video", *agent_args])
    agent, _ = plan_pusht.build_agent(args, torch.device(args.device))
    env = pusht_sim.make_env(max_episode_steps=None)
    env.reset(seed=0)
    out = []
    for k in indices:
        obs = protocols.start_p1_pair(env, load_pairs(pairs_path, 1, k)[0], agent)
        for _ in range(steps):
            obs, *_ = env.step(agent.act(obs, env))
        out += list(agent.latencies)
    return out


def main(argv=None) -> dict:
    argv, agent_args = split_at_dashes(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--pairs", required=True, help="the .npz of `benchmarks/p1_exported_pairs.py export`")
    p.add_argument("--indices", default="1,2,10", help="comma-separated pair indices (default 1,2,10)")
    p.add_argument("--steps", type=int, default=15, help="env steps per pair (default 15: 3 replans at most)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--out", default=None, help="also write the result as JSON here")
    a = p.parse_args(argv)
    if a.steps < 1 or a.threads < 1:
        raise SystemExit(f"error: --steps and --threads must be >= 1, got {a.steps} and {a.threads}")
    if not Path(a.pairs).is_file():
        raise SystemExit(f"error: {a.pairs}: no such file; write it with benchmarks/p1_exported_pairs.py export")
    torch.set_num_threads(a.threads)
    lat = replan_latencies(a.pairs, [int(i) for i in a.indices.split(",")], a.steps, agent_args)
    res = {"replans": len(lat), "mean_s": float(np.mean(lat)), "p95_s": float(np.percentile(lat, 95)),
           "threads": a.threads, "agent_args": agent_args, "indices": a.indices, "steps": a.steps,
           "date": time.strftime("%Y-%m-%d")}
    print(f"{res['replans']} replans: mean {res['mean_s']:.3f} s, p95 {res['p95_s']:.3f} s ({a.threads} threads)")
    if a.out:
        write_json(a.out, res)
    return res


if __name__ == "__main__":
    main()
