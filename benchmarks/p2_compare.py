"""Two P2 runs on the same seeds (or two P1 runs on the same pairs), seed by seed: which seeds each solved that the
other did not, and whether the difference is more than noise.

    python benchmarks/p2_compare.py runs/p2_default/results.json runs/p2_candidate/results.json
    python benchmarks/p2_compare.py p1_a.json,p1_b.json p1_new.json      # P1: several files make one run

Reads two results files (benchmarks/p2_seeds.py, agents/plan_pusht.py or benchmarks/p1_exported_pairs.py; a
comma-separated list joins the parts of one run) and pairs their episodes by reset seed (P2) or by the pair's
(episode, start frame) (P1); keys in only one run are left out and counted. Prints, for B against A: the keys solved
by B alone and by A alone, the two-sided sign test on those (exact binomial, p = 0.5), and the mean difference of
the per-episode max reward (P2) or final distance (P1) with its standard error. Why paired: on P2's 50 seeds a
success rate's 95% interval is about +-0.14 wide, while two agents on the same seeds differ on far fewer seeds than
that suggests.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def by_seed(paths: str | Path) -> dict:
    """{reset seed (P2) or (episode, start) pair (P1): episode dict} of one run's results files (comma-separated)."""
    out = {}
    for path in map(Path, str(paths).split(",")):
        if not path.is_file():
            raise SystemExit(f"error: {path}: no such file (a results.json of benchmarks/p2_seeds.py, plan_pusht or "
                             "benchmarks/p1_exported_pairs.py)")
        for e in json.loads(path.read_text())["episodes"]:
            extra = e.get("extra") or {}
            if extra.get("seed") is not None:
                key = int(extra["seed"])
            elif extra.get("start") is not None and extra.get("episode") is not None:
                key = (int(extra["episode"]), int(extra["start"]))
            else:
                raise SystemExit(f"error: {path}: episode {e.get('index')} has neither a reset seed (P2) nor a pair's "
                                 "episode and start (P1)")
            if key in out:
                raise SystemExit(f"error: {path}: {key} is in the run twice; join the parts of one run, not two runs")
            out[key] = e
    return out


def score(episode: dict) -> float:
    """What the difference is taken of: P1's final distance (lower is better), else P2's max reward."""
    final = (episode.get("extra") or {}).get("final_distance")
    return float(final) if final is not None else float(episode["max_reward"])


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact binomial p-value of `wins` against `losses` under p = 0.5 (1.0 when both are 0)."""
    n, k = wins + losses, min(wins, losses)
    if n == 0:
        return 1.0
    return min(1.0, 2.0 * sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n)


def compare(a: dict, b: dict) -> dict:
    """B against A on their common seeds: seeds solved by each alone, sign-test p, and the difference of `score`
    (P2 max reward, P1 final distance) with its SE."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        raise SystemExit("error: the two files share no seed; compare runs on the same seeds")
    b_only = [s for s in seeds if b[s]["success"] and not a[s]["success"]]
    a_only = [s for s in seeds if a[s]["success"] and not b[s]["success"]]
    diff = [score(b[s]) - score(a[s]) for s in seeds]
    what = "final_distance" if (a[seeds[0]].get("extra") or {}).get("final_distance") is not None else "max_reward"
    mean = sum(diff) / len(diff)
    var = sum((d - mean) ** 2 for d in diff) / max(1, len(diff) - 1)
    return {"seeds": len(seeds), "left_out": len(set(a) ^ set(b)),
            "solved_a": sum(bool(a[s]["success"]) for s in seeds), "solved_b": sum(bool(b[s]["success"]) for s in seeds),
            "b_only": b_only, "a_only": a_only, "sign_test_p": sign_test(len(b_only), len(a_only)),
            "score": what, "diff": mean, "diff_se": math.sqrt(var / len(diff))}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", help="results.json of the reference run (several, comma-separated: the parts of one run)")
    p.add_argument("b", help="results.json of the run compared with it (likewise)")
    args = p.parse_args(argv)
    r = compare(by_seed(args.a), by_seed(args.b))
    unit = "pairs" if r["score"] == "final_distance" else "seeds"
    print(f"{r['seeds']} common {unit} ({r['left_out']} in one file only): A solved {r['solved_a']}, B {r['solved_b']}\n"
          f"B alone: {len(r['b_only'])} {r['b_only']}\nA alone: {len(r['a_only'])} {r['a_only']}\n"
          f"sign test (two-sided) p = {r['sign_test_p']:.3f}; {r['score'].replace('_', ' ')} B - A = {r['diff']:+.3f} "
          f"(standard error {r['diff_se']:.3f})")
    return r


if __name__ == "__main__":
    main()
