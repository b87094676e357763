"""A trained SB3 policy as an evaluation-harness agent (`--agent sb3:PATH` of plan_pusht.py).

Real-trained policies read the simulator's keypoints + agent position (the state observation
they were trained on); dream-trained ones read the world model's latent state of the real frame.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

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
        from hclsm.envs.dream import latent_observation
        from hclsm.envs.wrappers import keypoint_observation

        if self.model is None:
            e = env.unwrapped
            return keypoint_observation(e.get_keypoints(e._block_shapes), e.agent.position)
        with torch.no_grad():
            f = torch.from_numpy(obs["pixels"]).permute(2, 0, 1)[None, None]
            return latent_observation(self.model.observe(f))[0].numpy()

    def act(self, obs, env):
        t0 = time.perf_counter()
        a, _ = self.policy.predict(self._obs(obs, env), deterministic=True)
        self.latencies.append(time.perf_counter() - t0)
        from hclsm.envs.wrappers import agent_to_world

        return agent_to_world(a)
