"""A PushT dataset's per-episode states and actions, without its frames: what the dynamics fits read.

    eps = StateEpisodes.open("data/states_4000")   # a states-only dataset (generate --no-images) ...
    eps = StateEpisodes.open("data/sim_cpu")       # ... or one with video, whose frames are not decoded
    train, val = eps.split(0.1, seed=0)            # the same episode split as PushTClips.split
    ep = train.episode(0)  # state (L, 2), action (L, 2) px float32; env_state (L, 10) float64 if the dataset has it

The block and agent dynamics learn from states alone, and a states-only dataset is cheap: the
simulator without rendering writes about 20x more steps per second than with video.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hclsm.data.clips import episode_rows, episode_split, open_lerobot, read_columns, validate_features


class StateEpisodes:
    """Episodes `episodes` (ids) of one dataset's per-frame arrays (hclsm.data.clips.read_columns)."""

    def __init__(self, arrays: dict, episodes: np.ndarray, root: Path):
        self.arrays, self.root = arrays, root
        self.episodes = np.asarray(episodes, dtype=np.int64)
        self.has_env_state = arrays.get("env_state") is not None

    @classmethod
    def open(cls, data: str | Path, root: str | Path | None = None) -> StateEpisodes:
        """A local LeRobot PushT dataset (or hub repo id), with or without video; DatasetError names the fix."""
        ds = open_lerobot(data, root)
        validate_features(ds.meta, images=False)
        return cls(read_columns(ds), np.arange(ds.meta.total_episodes), Path(ds.meta.root))

    def split(self, val_fraction: float = 0.1, seed: int = 0) -> tuple[StateEpisodes, StateEpisodes]:
        train, val = episode_split(self.episodes, val_fraction, seed)
        return StateEpisodes(self.arrays, train, self.root), StateEpisodes(self.arrays, val, self.root)

    def __len__(self) -> int:
        return len(self.episodes)

    def episode(self, e: int) -> dict:
        """Episode e: action, state (L, 2) px float32, reward (L,), env_state (L, 10) float64 when present."""
        return episode_rows(self.arrays, e)
