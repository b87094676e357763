"""A trained SB3 policy as an evaluation-harness agent (`--agent sb3:PATH` of plan_pusht.py).

Real-trained policies read the simulator's keypoints + agent position (the state observation
they were trained on); dream-trained ones read the world model's latent state of the real frame.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch


class SB3Agent:
    def __init__(self, path: str | Path, device: str = "cpu"):
        from stable_baselines3 import PPO, SAC

        path = Path(path)
        if not path.exists():
            raise SystemExit(f"error: SB3 policy {path} does not exist; train one with agents/train_sb3.py")
        meta_path = path.with_suffix(".json")
        self.meta = json.loads(meta_path.read_text()) if meta_path.exists() else {"algo": "ppo", "obs": "keypoints"}
        self.policy = (SAC if self.meta["algo"] == "sac" else PPO).load(path, device="cpu")
        self.model = None
        if self.meta["obs"] == "latent":
            from hclsm.training.checkpoint import load_model

            self.model = load_model(self.meta.get("checkpoint"), device)
        self.latencies: list[float] = []

    def reset(self, **_):
        self.latencies = []

    def _obs(self, obs, env):
        if self.model is None:
            e = env.unwrapped
            kp = e.get_keypoints(e._block_shapes).flatten()
            return (np.concatenate([kp, np.asarray(e.agent.position)]) / 512.0).clip(0, 1).astype(np.float32)
        with torch.no_grad():
            f = torch.from_numpy(obs["pixels"]).permute(2, 0, 1)[None, None]
            st = self.model.observe(f)
            return torch.cat([st.slots.flatten(1), st.alive], 1)[0].float().numpy()

    def act(self, obs, env):
        t0 = time.perf_counter()
        a, _ = self.policy.predict(self._obs(obs, env), deterministic=True)
        self.latencies.append(time.perf_counter() - t0)
        return ((np.clip(a, -1, 1) + 1.0) * 256.0).astype(np.float32)
