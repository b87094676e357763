"""Episodes an agent plays in the simulator, kept as a states-only LeRobot dataset (hclsm.data.states reads it).

The dynamics fits learn from the generator's scripted policies. A planner visits other states: it pushes
the T near its goal in small, exact moves that scripted policies rarely make. Recording what the planner
met in the real simulator (`agents/plan_pusht.py --record DIR`) lets a refit learn those states too: one
round of data aggregation, each recorded step a real env step that the results must count.

    rec = EpisodeRecorder()
    protocols.run_p2(agent, seeds, on_step=rec.step)
    rec.write("runs/recorded")        # states, actions, rewards, as hclsm.data.generate --no-images writes
    rec.write("runs/recorded.npz")    # the same arrays in one .npz, without lerobot (or PyAV) installed

The .npz form is for machines without lerobot's writer (the GPU image has no PyAV to carry): turn the files
into one dataset on a machine that has it,

    python -m hclsm.data.record runs/a/recorded.npz runs/b/recorded.npz --out runs/recorded
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hclsm.atomic import written_atomically
from hclsm.envs.pusht_sim import ENV_STATE_DIM


class EpisodeRecorder:
    """Collects (state before the step, action, reward, info, done) per env step, one list per episode index."""

    def __init__(self, policy: str = "planner"):
        self.policy = policy
        self._steps: dict[int, list] = {}

    def step(self, episode: int, env_state: np.ndarray, action, reward: float, info: dict, done: bool) -> None:
        """One env step of episode `episode`: env_state (10,) as hclsm.envs.pusht_sim.get_state before it."""
        env_state = np.asarray(env_state, dtype=np.float64)
        if env_state.shape != (ENV_STATE_DIM,):
            raise ValueError(f"env_state must be ({ENV_STATE_DIM},) from pusht_sim.get_state; got {env_state.shape}")
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (2,) or not np.isfinite(a).all():
            raise ValueError(f"action must be 2 finite numbers (px); got {action!r}")
        self._steps.setdefault(episode, []).append((env_state, a, float(reward), dict(info), bool(done)))

    def episodes(self, finished: int | None = None) -> list[dict]:
        """Per recorded episode, in index order, the arrays `hclsm.data.generate.rollout` returns (no frames);
        the last step of each is marked done, as the generator marks an episode's end. finished: keep only
        episodes 0 .. finished - 1 (an interrupted run's last episode is not whole)."""
        from hclsm.data.generate import episode_arrays

        out = []
        for k in sorted(k for k in self._steps if finished is None or k < finished):
            states, actions, rewards, infos, dones = zip(*self._steps[k], strict=True)
            out.append(episode_arrays(k, self.policy, states, actions, rewards, infos, dones[:-1] + (True,)))
        return out

    def write(self, out: str | Path, overwrite: bool = False, finished: int | None = None) -> Path:
        """The recorded episodes as a states-only LeRobot dataset at `out` (hclsm.data.generate.write_episodes),
        or, where `out` ends in .npz, as one .npz file (save_npz) that `python -m hclsm.data.record` converts."""
        if str(out).endswith(".npz"):
            return save_npz(out, self.episodes(finished), overwrite=overwrite)
        from hclsm.data.generate import write_episodes

        return write_episodes(out, self.episodes(finished), overwrite=overwrite)


def save_npz(out: str | Path, episodes: list[dict], overwrite: bool = False) -> Path:
    """Episodes (dicts as hclsm.data.generate.episode_arrays returns) as one .npz, keys '<k>/<feature>' for the
    k-th episode; written to a temporary name and renamed, so an interrupted write leaves no .npz behind."""
    out = Path(out)
    if not episodes:
        raise ValueError("no episodes to write")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists; name a new file (nothing is overwritten)")
    arrays = {}
    for k, ep in enumerate(episodes):
        for name, value in ep.items():
            arrays[f"{k}/{name}"] = np.asarray(value)
    with written_atomically(out, out.name + ".partial.npz") as tmp:
        np.savez_compressed(tmp, **arrays)
    return out


def load_npz(path: str | Path) -> list[dict]:
    """save_npz's episodes back, in order, each as the dict it was saved from ('index' and 'policy' as int, str)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (an .npz that plan_pusht --record FILE.npz wrote)")
    with np.load(path, allow_pickle=False) as z:
        keys = list(z.keys())
        if not keys or any("/" not in k for k in keys):
            raise ValueError(f"{path} is not an episode file of hclsm.data.record.save_npz (keys {keys[:3]}...)")
        episodes: dict[int, dict] = {}
        for key in keys:
            k, name = key.split("/", 1)
            episodes.setdefault(int(k), {})[name] = z[key]
    out = [episodes[k] for k in sorted(episodes)]
    for ep in out:
        ep["index"], ep["policy"] = int(ep["index"]), str(ep["policy"])
    return out


def main(argv: list[str] | None = None) -> Path:
    p = argparse.ArgumentParser(prog="python -m hclsm.data.record",
                                description="Join .npz episode files (plan_pusht --record FILE.npz) into one "
                                            "states-only LeRobot dataset, which the dynamics fits read.")
    p.add_argument("files", nargs="+", help=".npz files of plan_pusht --record FILE.npz (p2_seeds --record-npz)")
    p.add_argument("--out", required=True, help="dataset folder to create")
    args = p.parse_args(argv)
    from hclsm.data.generate import write_episodes

    try:
        episodes = [ep for f in args.files for ep in load_npz(f)]
    except (OSError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    for i, ep in enumerate(episodes):  # one index per episode of the joined dataset
        ep["index"] = i
    out = write_episodes(args.out, episodes)
    print(f"wrote {out}: {len(episodes)} episodes, {sum(len(e['action']) for e in episodes)} env steps "
          f"from {len(args.files)} files")
    return out


if __name__ == "__main__":
    main()
