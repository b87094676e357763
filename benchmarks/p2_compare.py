"""Two P2 runs on the same seeds, seed by seed: which seeds each solved that the other did not, and whether the
difference is more than noise.

    python benchmarks/p2_compare.py runs/p2_default/results.json runs/p2_candidate/results.json

Reads two results.json files (benchmarks/p2_seeds.py or agents/plan_pusht.py) and pairs their episodes by reset
seed; seeds in only one file are left out and counted. Prints, for B against A: the seeds solved by B alone and by
A alone, the two-sided sign test on those (exact binomial, p = 0.5), and the mean difference of the per-seed max
reward with its standard error. Why paired: on P2's 50 seeds a success rate's 95% interval is about +-0.14 wide,
while two agents on the same seeds differ on far fewer seeds than that suggests.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def by_seed(path: str | Path) -> dict[int, dict]:
    """{reset seed: episode dict} of a results.json."""
    path = Path(path)
    if not path.is_file():
        raise SystemExit(f"error: {path}: no such file (a results.json of benchmarks/p2_seeds.py or plan_pusht)")
    episodes = json.loads(path.read_text())["episodes"]
    out = {}
    for e in episodes:
        seed = (e.get("extra") or {}).get("seed")
        if seed is None:
            raise SystemExit(f"error: {path}: episode {e.get('index')} has no reset seed; is it a P2 results.json?")
        out[int(seed)] = e
    return out


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact binomial p-value of `wins` against `losses` under p = 0.5 (1.0 when both are 0)."""
    n, k = wins + losses, min(wins, losses)
    if n == 0:
        return 1.0
    return min(1.0, 2.0 * sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n)


def compare(a: dict[int, dict], b: dict[int, dict]) -> dict:
    """B against A on their common seeds: seeds solved by each alone, sign-test p, max-reward difference and SE."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        raise SystemExit("error: the two files share no seed; compare runs on the same seeds")
    b_only = [s for s in seeds if b[s]["success"] and not a[s]["success"]]
    a_only = [s for s in seeds if a[s]["success"] and not b[s]["success"]]
    diff = [b[s]["max_reward"] - a[s]["max_reward"] for s in seeds]
    mean = sum(diff) / len(diff)
    var = sum((d - mean) ** 2 for d in diff) / max(1, len(diff) - 1)
    return {"seeds": len(seeds), "left_out": len(set(a) ^ set(b)),
            "solved_a": sum(bool(a[s]["success"]) for s in seeds), "solved_b": sum(bool(b[s]["success"]) for s in seeds),
            "b_only": b_only, "a_only": a_only, "sign_test_p": sign_test(len(b_only), len(a_only)),
            "max_reward_diff": mean, "max_reward_diff_se": math.sqrt(var / len(diff))}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", help="results.json of the reference run")
    p.add_argument("b", help="results.json of the run compared with it")
    args = p.parse_args(argv)
    r = compare(by_seed(args.a), by_seed(args.b))
    print(f"{r['seeds']} common seeds ({r['left_out']} in one file only): A solved {r['solved_a']}, B {r['solved_b']}\n"
          f"B alone: {len(r['b_only'])} {r['b_only']}\nA alone: {len(r['a_only'])} {r['a_only']}\n"
          f"sign test (two-sided) p = {r['sign_test_p']:.3f}; max reward B - A = {r['max_reward_diff']:+.3f} "
          f"(standard error {r['max_reward_diff_se']:.3f})")
    return r


if __name__ == "__main__":
    main()
