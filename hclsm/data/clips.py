"""LeRobot PushT dataset -> training clips (T frames + T actions), read from a decoded frame cache.

    ds = PushTClips.open("data/pusht_sim")              # local root
    ds = PushTClips.open("lerobot/pusht")               # hub repo id (when the hub is reachable)
    ds = PushTClips.open("data/pusht_sim.npz")          # episodes as arrays (generate --out X.npz; no lerobot)
    train, val = ds.split(val_fraction=0.1, seed=0)     # episode-level split
    clip = train[0]   # frames (T,3,96,96) uint8, actions (T,2) in [-1,1], mask (T,), ...

Any dataset with lerobot/pusht's features works; `observation.environment_state` is optional.
Video is decoded once, sequentially, into a uint8 memmap (`<root>/hclsm_cache/frames.u8`), so
training reads clips at memory speed instead of seeking in video per sample.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import threading
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from hclsm.data.features import (
    ACTION_KEY,
    ENV_STATE_KEY,
    IMAGE_KEY,
    IMAGE_SHAPE,
    PUSHT_FPS,
    REQUIRED_KEYS,
    STATE_KEY,
)
from hclsm.data.normalize import ActionNormalizer


class DatasetError(ValueError):
    """A dataset that cannot be used, with the reason and the fix in the message."""


def _is_repo_id(s: str) -> bool:
    """'owner/name' (a hub repo id) rather than a local path."""
    return re.fullmatch(r"[\w.-]+/[\w.-]+", s) is not None and not s.startswith(".")


def open_lerobot(data: str | Path, root: str | Path | None = None):
    """Open a LeRobotDataset from a local folder or a hub repo id, with errors that name the fix."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    data = str(data)
    local = Path(root) if root is not None else Path(data).expanduser()
    if root is not None or local.exists() or not _is_repo_id(data):
        if not local.exists():
            raise DatasetError(
                f"dataset path {local} does not exist. Generate one with "
                f"`python -m hclsm.data.generate --out {local}`, or pass a hub repo id such as lerobot/pusht."
            )
        if not (local / "meta" / "info.json").exists():
            partial = local.with_name(local.name + ".partial")
            hint = f" ({partial} is an interrupted generation: run it again)" if partial.exists() else ""
            raise DatasetError(
                f"{local} is not a LeRobot dataset (no meta/info.json){hint}. Point --data at the folder that "
                "holds meta/, data/ and videos/."
            )
        repo_id = data if root is not None else f"local/{local.name}"
        return LeRobotDataset(repo_id, root=local, video_backend="pyav")
    try:
        return LeRobotDataset(data, video_backend="pyav")
    except Exception as e:  # hub unreachable / offline / unknown repo
        raise DatasetError(
            f"could not open {data!r} from the Hugging Face hub ({type(e).__name__}: {e}). Offline machines "
            "must use a local dataset: `python -m hclsm.data.generate --out data/pusht_sim`, then --data data/pusht_sim."
        ) from e


def validate_features(meta, images: bool = True) -> None:
    """Raise DatasetError unless the dataset has PushT's fps and feature names, and (images) its image shape.
    images=False: the states and actions only (what `hclsm.data.states` reads; `generate --no-images` writes)."""
    feats = meta.features
    required = REQUIRED_KEYS if images else tuple(k for k in REQUIRED_KEYS if k != IMAGE_KEY)
    missing = [k for k in required if k not in feats]
    if missing:
        hint = (" It is a states-only dataset (`python -m hclsm.data.generate --no-images`): the dynamics fits "
                "read it, models that see frames need a dataset with video.") if missing == [IMAGE_KEY] else ""
        raise DatasetError(
            f"dataset at {meta.root} lacks features {missing} (it has {sorted(feats)}). HCLSM needs lerobot/pusht's "
            f"names: {list(required)}.{hint}"
        )
    if meta.fps != PUSHT_FPS:
        raise DatasetError(f"dataset fps is {meta.fps}, PushT is {PUSHT_FPS}: resample it or regenerate it.")
    if images:
        shape = tuple(feats[IMAGE_KEY]["shape"])
        if shape != IMAGE_SHAPE:
            raise DatasetError(
                f"{IMAGE_KEY} has shape {shape}; HCLSM expects {IMAGE_SHAPE} (height, width, channel) 96x96 RGB."
            )
    if tuple(feats[ACTION_KEY]["shape"]) != (2,):
        raise DatasetError(f"{ACTION_KEY} has shape {feats[ACTION_KEY]['shape']}, expected (2,) (target x, y).")


def read_columns(ds) -> dict:
    """A LeRobotDataset's per-frame arrays (no frames): action, state (N, 2) float32, reward (N,), env_state
    (N, 10) float64 or None, and per episode ep_from, ep_len (E,) int64. Raises DatasetError on non-finite actions."""
    meta = ds.meta
    # Arrow, not lerobot's torch transform: that one casts float64 to float32, and exact
    # simulator restores need the float64 environment state.
    table = ds.hf_dataset.with_format("arrow")[:]

    def column(key, dtype):
        col = table.column(key).combine_chunks()
        if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
            col = col.flatten()
        return np.asarray(col, dtype=dtype).reshape(len(table), -1)

    arrays = {
        "action": column(ACTION_KEY, np.float32),
        "state": column(STATE_KEY, np.float32),
        "reward": column("next.reward", np.float32).reshape(-1),
        "env_state": column(ENV_STATE_KEY, np.float64) if ENV_STATE_KEY in meta.features else None,
    }
    eps = meta.episodes
    arrays["ep_from"] = np.asarray(eps["dataset_from_index"], dtype=np.int64)
    arrays["ep_len"] = np.asarray(eps["length"], dtype=np.int64)
    if not np.isfinite(arrays["action"]).all():
        raise DatasetError(f"dataset at {meta.root} has non-finite actions; regenerate or clean it.")
    return arrays


def episode_rows(arrays: dict, e: int) -> dict:
    """Episode e of read_columns' arrays: action, state (L, 2), reward (L,), and env_state (L, 10) when present."""
    lo, n = int(arrays["ep_from"][e]), int(arrays["ep_len"][e])
    out = {k: arrays[k][lo:lo + n] for k in ("action", "state", "reward")}
    if arrays["env_state"] is not None:
        out["env_state"] = arrays["env_state"][lo:lo + n]
    return out


def episode_split(episodes: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Episode ids -> (training ids, validation ids), sorted, disjoint; at least one validation episode when
    there are >= 2 and val_fraction > 0."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    perm = np.random.default_rng(seed).permutation(episodes)
    n_val = int(round(len(perm) * val_fraction))
    if val_fraction > 0 and len(perm) >= 2:
        n_val = max(n_val, 1)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def window_starts(clips, span: int, first: int = 0) -> list[tuple[int, int]]:
    """Every (episode, first frame) window of `span` consecutive frames of `clips` (PushTClips or a split of it),
    none starting before frame `first`, in episode order."""
    return [(int(e), s) for e in clips.episodes for s in range(first, int(clips.ep_len[e]) - span + 1)]


def draw(rng: np.random.Generator, items: list, k: int) -> list:
    """k distinct elements of `items` drawn by `rng` (all of them, in a random order, if there are fewer)."""
    return [items[i] for i in rng.choice(len(items), size=min(k, len(items)), replace=False)]


def _fingerprint(meta) -> str:
    info = {"episodes": meta.total_episodes, "frames": meta.total_frames, "fps": meta.fps,
            "features": {k: list(v["shape"]) for k, v in meta.features.items()}}
    return hashlib.sha1(json.dumps(info, sort_keys=True).encode()).hexdigest()[:16]


def decode_all_frames(ds) -> np.ndarray:
    """Every frame of IMAGE_KEY in dataset order, (N, 96, 96, 3) uint8, by sequential decoding."""
    import av

    meta = ds.meta
    out = np.empty((meta.total_frames, *IMAGE_SHAPE), dtype=np.uint8)
    eps = meta.episodes
    by_file: dict[Path, list[tuple[int, int, float]]] = {}
    for e in range(meta.total_episodes):
        row = eps[e]
        span = round((float(row[f"videos/{IMAGE_KEY}/to_timestamp"]) - float(row[f"videos/{IMAGE_KEY}/from_timestamp"]))
                     * meta.fps)
        if span != int(row["length"]):  # lerobot's streaming encoder drops frames when its queue fills
            raise DatasetError(f"episode {e} of {meta.root} has {span} video frames for {int(row['length'])} rows: "
                               "frames were dropped while encoding, so the video no longer lines up with the "
                               "states; regenerate the dataset (hclsm.data.generate no longer drops frames)")
        path = Path(meta.root) / meta.get_video_file_path(e, IMAGE_KEY)
        by_file.setdefault(path, []).append(
            (int(row["dataset_from_index"]), int(row["length"]), float(row[f"videos/{IMAGE_KEY}/from_timestamp"])))
    for path, spans in by_file.items():
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            frames = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
        for start, length, t0 in spans:
            first = int(round(t0 * meta.fps))
            if first + length > len(frames):
                raise DatasetError(f"video {path} has {len(frames)} frames, episode needs {first + length}: "
                                   "the dataset is truncated; regenerate it.")
            out[start:start + length] = np.stack(frames[first:first + length])
    return out


def build_frame_cache(ds, cache_dir: Path) -> np.memmap:
    """Decode once into cache_dir/frames.u8 (+ cache.json written last); reuse when it matches."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    data_path, meta_path = cache_dir / "frames.u8", cache_dir / "cache.json"
    shape = (ds.meta.total_frames, *IMAGE_SHAPE)
    fp = _fingerprint(ds.meta)
    if meta_path.exists():
        try:
            info = json.loads(meta_path.read_text())
        except json.JSONDecodeError:
            info = None
        expected = int(np.prod(shape))
        if info is None or info.get("fingerprint") != fp or tuple(info.get("shape", ())) != shape:
            raise DatasetError(f"frame cache {cache_dir} does not match the dataset (corrupt or stale): delete "
                               f"{cache_dir} and it is rebuilt on the next run.")
        if not data_path.exists() or data_path.stat().st_size != expected:
            size = data_path.stat().st_size if data_path.exists() else "missing"
            raise DatasetError(f"frame cache {data_path} is corrupt (size {size}, expected {expected} bytes): "
                               f"delete {cache_dir} and it is rebuilt on the next run.")
        return np.memmap(data_path, dtype=np.uint8, mode="r", shape=shape)
    frames = decode_all_frames(ds)
    # Temporary names of this process's own: two trainings started together on one dataset both
    # build the cache, and with one shared temporary file the second rename found it gone. Both
    # write the same bytes, so whichever rename lands last is the cache.
    tag = f"{os.getpid()}.{threading.get_ident()}.tmp"
    tmp = data_path.with_name(f"{data_path.name}.{tag}")
    mm = np.memmap(tmp, dtype=np.uint8, mode="w+", shape=shape)
    mm[:] = frames
    mm.flush()
    del mm
    os.replace(tmp, data_path)
    meta_tmp = meta_path.with_name(f"{meta_path.name}.{tag}")
    meta_tmp.write_text(json.dumps({"fingerprint": fp, "shape": list(shape)}))
    os.replace(meta_tmp, meta_path)  # a reader never sees a half-written cache.json
    return np.memmap(data_path, dtype=np.uint8, mode="r", shape=shape)


class PushTClips(torch.utils.data.Dataset):
    """Clips of `clip_len` frames from a set of episodes of one PushT dataset.

    Item i is a dict: frames (T,3,96,96) uint8, actions (T,2) in [-1,1], mask (T,) bool
    (False on padding past an episode's end), reward (T,), agent_pos (T,2) in [-1,1],
    and env_state (T,10) float64 when the dataset has it.
    """

    def __init__(self, arrays: dict, frames: np.ndarray, episodes: np.ndarray, clip_len: int,
                 normalizer: ActionNormalizer, root: Path, stride: int = 1):
        if clip_len < 1:
            raise ValueError(f"clip_len must be >= 1, got {clip_len}")
        self.arrays, self.frames, self.clip_len, self.normalizer, self.root = arrays, frames, clip_len, normalizer, root
        self.episodes = np.asarray(episodes, dtype=np.int64)
        self.ep_from, self.ep_len = arrays["ep_from"], arrays["ep_len"]
        starts = []
        for e in self.episodes:
            last = max(int(self.ep_len[e]) - clip_len, 0)
            starts.extend((int(e), s) for s in range(0, last + 1, stride))
        self.index = np.asarray(starts, dtype=np.int64).reshape(-1, 2)
        self.has_env_state = arrays.get("env_state") is not None

    @classmethod
    def open(cls, data: str | Path, clip_len: int = 16, root: str | Path | None = None,
             cache_dir: str | Path | None = None, stride: int = 1) -> PushTClips:
        if str(data).endswith(".npz"):
            return cls.from_npz(data, clip_len, stride)
        ds = open_lerobot(data, root)
        validate_features(ds.meta)
        meta = ds.meta
        arrays = read_columns(ds)
        normalizer = ActionNormalizer.from_stats(meta.stats[ACTION_KEY])
        cache = Path(cache_dir) if cache_dir is not None else Path(meta.root) / "hclsm_cache"
        frames = build_frame_cache(ds, cache)
        return cls(arrays, frames, np.arange(meta.total_episodes), clip_len, normalizer, Path(meta.root), stride)

    @classmethod
    def from_npz(cls, path: str | Path, clip_len: int = 16, stride: int = 1) -> PushTClips:
        """Episodes that `python -m hclsm.data.generate --out X.npz` wrote (frames included), all in memory; the
        action normaliser from their actions' min / max, as lerobot's stats give it for a dataset folder."""
        from hclsm.data.record import load_npz

        path = Path(path)
        try:
            eps = load_npz(path)
        except (FileNotFoundError, ValueError) as e:
            raise DatasetError(str(e)) from None
        missing = sorted({k for e in eps for k in (IMAGE_KEY, STATE_KEY, ACTION_KEY, "next.reward") if k not in e})
        if missing:
            raise DatasetError(f"{path} lacks {missing}: write it with `python -m hclsm.data.generate --out {path}` "
                               f"(without --no-images: the world model trains on frames)")
        frames = np.concatenate([e[IMAGE_KEY] for e in eps])
        if frames.shape[1:] != IMAGE_SHAPE or frames.dtype != np.uint8:
            raise DatasetError(f"{path}: frames are {frames.dtype} {frames.shape[1:]}, not uint8 {IMAGE_SHAPE}")
        lens = np.array([len(e[ACTION_KEY]) for e in eps], dtype=np.int64)
        arrays = {"action": np.concatenate([e[ACTION_KEY] for e in eps]).astype(np.float32),
                  "state": np.concatenate([e[STATE_KEY] for e in eps]).astype(np.float32),
                  "reward": np.concatenate([e["next.reward"] for e in eps]).astype(np.float32).reshape(-1),
                  "env_state": (np.concatenate([e[ENV_STATE_KEY] for e in eps]).astype(np.float64)
                                if all(ENV_STATE_KEY in e for e in eps) else None),
                  "ep_from": np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64), "ep_len": lens}
        if len(frames) != int(lens.sum()):
            raise DatasetError(f"{path} has {len(frames)} frames for {int(lens.sum())} steps; regenerate it")
        if not np.isfinite(arrays["action"]).all():
            raise DatasetError(f"{path} has non-finite actions; regenerate or clean it.")
        normalizer = ActionNormalizer.from_stats({"min": arrays["action"].min(0), "max": arrays["action"].max(0)})
        return cls(arrays, frames, np.arange(len(eps)), clip_len, normalizer, path, stride)

    def subset(self, episodes, clip_len: int | None = None, stride: int = 1) -> PushTClips:
        return PushTClips(self.arrays, self.frames, episodes, clip_len or self.clip_len, self.normalizer,
                          self.root, stride)

    def split(self, val_fraction: float = 0.1, seed: int = 0) -> tuple[PushTClips, PushTClips]:
        """Episode-level split (no episode in both; `episode_split`)."""
        train, val = episode_split(self.episodes, val_fraction, seed)
        return self.subset(train), self.subset(val)

    def __len__(self) -> int:
        return len(self.index)

    def _rows(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        e, s = self.index[i]
        n = min(self.clip_len, int(self.ep_len[e]) - int(s))
        rows = self.ep_from[e] + s + np.arange(self.clip_len)
        rows[n:] = rows[n - 1]  # pad by repeating the last real frame
        mask = np.arange(self.clip_len) < n
        return rows, mask

    def __getitem__(self, i: int) -> dict:
        rows, mask = self._rows(int(i))
        return self._gather(rows[None], mask[None], squeeze=True)

    def get_batch(self, idx) -> dict:
        """Batched read of items `idx` (B,) -> the item dict with a leading B axis."""
        rows, masks = zip(*(self._rows(int(i)) for i in idx), strict=True)
        return self._gather(np.stack(rows), np.stack(masks))

    def _gather(self, rows: np.ndarray, mask: np.ndarray, squeeze: bool = False) -> dict:
        a = self.arrays
        frames = self.frames[rows.reshape(-1)].reshape(*rows.shape, *IMAGE_SHAPE)
        act = np.where(mask[..., None], self.normalizer.normalize(a["action"][rows]), 0.0)  # 0 past the end
        out = {
            "frames": torch.from_numpy(np.ascontiguousarray(frames.transpose(0, 1, 4, 2, 3))),
            "actions": torch.from_numpy(act).float(),
            "mask": torch.from_numpy(mask),
            "reward": torch.from_numpy(a["reward"][rows] * mask),
            "agent_pos": torch.from_numpy(self.normalizer.normalize(a["state"][rows])).float(),
        }
        if a["env_state"] is not None:
            out["env_state"] = torch.from_numpy(a["env_state"][rows])
        if squeeze:
            out = {k: v[0] for k, v in out.items()}
        return out

    def median_frame(self, n: int = 512, seed: int = 0) -> torch.Tensor:
        """Per-pixel median of up to n random frames of these episodes: the static scene, (3, 96, 96) uint8."""
        rows = np.concatenate([np.arange(self.ep_from[e], self.ep_from[e] + self.ep_len[e]) for e in self.episodes])
        pick = np.sort(np.random.default_rng(seed).choice(rows, size=min(n, len(rows)), replace=False))
        return torch.from_numpy(np.median(np.asarray(self.frames[pick]), axis=0).astype(np.uint8)).permute(2, 0, 1)

    def episode(self, e: int) -> dict:
        """Whole episode e as arrays (frames (L,96,96,3) uint8, action/state in world units, env_state)."""
        lo, n = int(self.ep_from[e]), int(self.ep_len[e])
        return {"frames": np.asarray(self.frames[lo:lo + n])} | episode_rows(self.arrays, e)
