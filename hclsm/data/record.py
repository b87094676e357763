"""Episodes an agent plays in the simulator, kept as a states-only LeRobot dataset (hclsm.data.states reads it).

The dynamics fits learn from the generator's scripted policies. A planner visits other states: it pushes
the T near its goal in small, exact moves that scripted policies rarely make. Recording what the planner
met in the real simulator (`agents/plan_pusht.py --record DIR`) lets a refit learn those states too: one
round of data aggregation, each recorded step a real env step that the results must count.

    rec = EpisodeRecorder()
    protocols.run_p2(agent, seeds, on_step=rec.step)
    rec.write("runs/recorded")        # states, actions, rewards, as hclsm.data.generate --no-images writes
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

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
        """The recorded episodes as a states-only LeRobot dataset at `out` (hclsm.data.generate.write_episodes)."""
        from hclsm.data.generate import write_episodes

        return write_episodes(out, self.episodes(finished), overwrite=overwrite)
