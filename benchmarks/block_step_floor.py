"""How far below the learned block dynamics' one-step error could a model of the block's state go?

    python benchmarks/block_step_floor.py --data data/val20                 # 20 episodes, CPU, about 10 s
    python benchmarks/block_step_floor.py --data data/val20 --block-dynamics runs/bd.pt

For each pushed step of the dataset (the block moved), the simulator is restored to the recorded state
(`hclsm.envs.pusht_sim.restore`: a fresh space, so pymunk's cached contact impulses are gone) and stepped
with the recorded action, once as recorded and once with the block's velocity zeroed. The mean
T-keypoint distance to the recorded next pose is what the state alone leaves unexplained: the learned
block dynamics see the agent's positions and the action but no velocity of the block. Printed beside
the learned block dynamics' one-step error and copy-last's on the same steps.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.common import write_result  # noqa: E402
from hclsm.envs import pusht_sim  # noqa: E402
from hclsm.planners.costs import pose_distance  # noqa: E402
from hclsm.training.fit_block_dynamics import episodes_of, rollout, windows  # noqa: E402
from hclsm.world_model.block_dynamics import load_block_dynamics  # noqa: E402


def restored_step_errors(states: np.ndarray, actions: np.ndarray, env, zero_block_velocity: bool) -> np.ndarray:
    """states (L, 10) float64, actions (L, 2) of one episode -> (pushed steps,) keypoint distance (px) between
    the restored-and-stepped next block pose and the recorded one."""
    out = []
    for t in range(1, len(actions) - 1):  # from t = 1, as the learned model's windows (they need t - 1)
        if np.abs(states[t + 1, :3] - states[t, :3]).max() <= 1e-3:
            continue
        s = states[t].copy()
        if zero_block_velocity:
            s[3:6] = 0.0
        pusht_sim.restore(env, s)
        env.step(actions[t])
        nxt = pusht_sim.get_state(env)[:3]
        out.append(pose_distance(torch.as_tensor(nxt), torch.tensor(states[t + 1, :3])).item())
    return np.asarray(out)


def main(argv=None) -> dict:
    from hclsm.data.states import StateEpisodes

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="data/val20", help="dataset with observation.environment_state")
    p.add_argument("--block-dynamics", default=None, help="default: the shipped checkpoints/block_dynamics.pt")
    p.add_argument("--out", default=None, help="results folder (default benchmarks/results/<device>)")
    args = p.parse_args(argv)
    data = StateEpisodes.open(args.data)
    env = pusht_sim.make_env(obs_type="state", max_episode_steps=None)
    rows = {}
    for name, zero in (("simulator, restored state", False), ("simulator, block velocity zeroed", True)):
        errs = np.concatenate([restored_step_errors(ep["env_state"], ep["action"], env, zero)
                               for ep in (data.episode(int(e)) for e in data.episodes)])
        rows[name] = errs
    one = windows(episodes_of(data), 1)
    with torch.no_grad():
        pred = rollout(load_block_dynamics(args.block_dynamics), one)[:, 0]
    true, start = one["block"][:, 1], one["block"][:, 0]
    pushed = (true - start).abs().amax(-1) > 1e-3
    rows["learned block dynamics"] = pose_distance(pred[pushed], true[pushed]).numpy()
    rows["copy-last"] = pose_distance(start[pushed], true[pushed]).numpy()
    table = {k: {"mean_px": float(v.mean()), "median_px": float(np.median(v)), "p90_px": float(np.percentile(v, 90)),
                 "steps": int(len(v))} for k, v in rows.items()}
    md = [f"One pushed step of {args.data}: mean T-keypoint distance to the recorded next pose (px)", "",
          "| model of the step | mean | median | p90 | pushed steps |", "|---|---|---|---|---|"]
    md += [f"| {k} | {r['mean_px']:.2f} | {r['median_px']:.2f} | {r['p90_px']:.2f} | {r['steps']} |"
           for k, r in table.items()]
    result = {"data": str(args.data), "block_dynamics": args.block_dynamics or "shipped", "rows": table}
    path = write_result("block_step_floor", result, "\n".join(md) + "\n", Path(args.out) if args.out else None)
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
