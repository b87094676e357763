"""Fit the agent's proprioceptive dynamics (hclsm.world_model.agent_dynamics) to a dataset's states and actions.

    python -m hclsm.training.fit_agent_dynamics --data data/sim_cpu --val-data data/val20 --out checkpoints/agent_dynamics.json

Uses `observation.state` (agent xy) and `action` only, so any LeRobot PushT dataset works, lerobot/pusht
included, and states-only datasets (`generate --no-images`). Prints and records the held-out RMS one-step error beside copy-last's.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from hclsm.world_model.agent_dynamics import AgentDynamics


def episodes_of(clips) -> list[tuple[np.ndarray, np.ndarray]]:
    """(agent positions (T, 2), actions (T, 2)) px per episode."""
    return [(ep["state"], ep["action"]) for ep in (clips.episode(int(e)) for e in clips.episodes)]


def copy_last_rms(episodes) -> float:
    d = np.concatenate([np.asarray(p[2:], np.float64) - np.asarray(p[1:-1], np.float64) for p, _ in episodes])
    return float(np.sqrt((d ** 2).mean()))


def main(argv=None) -> dict:
    from hclsm.data.clips import DatasetError
    from hclsm.data.states import StateEpisodes

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="dataset (local LeRobot root or repo id)")
    p.add_argument("--val-data", default=None, help="held-out dataset (default: a tenth of --data's episodes)")
    p.add_argument("--out", required=True, help="JSON file to write, e.g. checkpoints/agent_dynamics.json")
    args = p.parse_args(argv)
    t0 = time.time()
    try:
        clips = StateEpisodes.open(args.data)  # states and actions only: no frame is decoded
        train, val = (clips, StateEpisodes.open(args.val_data)) if args.val_data else clips.split(0.1, seed=0)
        tr, va = episodes_of(train), episodes_of(val)
        dyn = AgentDynamics.fit(tr)
    except (DatasetError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    dyn.record = {"data": str(args.data), "val_data": str(args.val_data or f"{args.data} (10% of episodes)"),
                  "train_episodes": len(tr), "val_episodes": len(va), "held_out_rms_px": dyn.rms_error(va),
                  "copy_last_rms_px": copy_last_rms(va), "date": time.strftime("%Y-%m-%d")}
    dyn.save(args.out)
    r = dyn.record
    print(f"coefficients {[round(c, 5) for c in dyn.coef]}; held-out one-step RMS {r['held_out_rms_px']:.2e} px "
          f"(copy-last {r['copy_last_rms_px']:.2f} px); wrote {args.out} in {time.time() - t0:.1f} s")
    return r


if __name__ == "__main__":
    main()
