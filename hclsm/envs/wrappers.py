"""Wrappers that give SB3 what it expects: actions in [-1, 1]^2, float32 observations in [0, 1]."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces


def agent_to_world(a) -> np.ndarray:
    """(..., 2) agent actions in [-1, 1] (clipped) -> gym_pusht targets in [0, 512], float32."""
    return ((np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0) + 1.0) * 256.0).astype(np.float32)


def keypoint_observation(keypoints, agent_pos) -> np.ndarray:
    """8 T keypoints (16,) + agent xy (2,) in px -> (18,) float32 in [0, 1]: what real-env SB3 policies see."""
    return (np.concatenate([np.ravel(keypoints), np.ravel(agent_pos)]) / 512.0).clip(0, 1).astype(np.float32)


class NormalizedAction(gym.ActionWrapper):
    """Agent actions in [-1, 1]^2 <-> gym_pusht's absolute targets in [0, 512]^2."""

    def __init__(self, env):
        super().__init__(env)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def action(self, a):
        a = np.asarray(a, dtype=np.float32)
        if not np.isfinite(a).all():
            raise ValueError(f"action contains NaN or inf: {a}")
        return agent_to_world(a)

    @staticmethod
    def to_agent(world: np.ndarray) -> np.ndarray:
        return (np.asarray(world, dtype=np.float32) / 256.0 - 1.0).astype(np.float32)


class KeypointObservation(gym.ObservationWrapper):
    """gym_pusht `environment_state_agent_pos` -> (18,) float32 = 8 T keypoints + agent xy, divided by 512."""

    def __init__(self, env):
        super().__init__(env)
        self.observation_space = spaces.Box(0.0, 1.0, (18,), np.float32)

    def observation(self, obs):
        return keypoint_observation(obs["environment_state"], obs["agent_pos"])


def make_real_env(max_episode_steps: int = 300) -> gym.Env:
    """The real simulator as SB3 sees it: keypoint observations, normalised actions."""
    from hclsm.envs import pusht_sim

    env = pusht_sim.make_env(obs_type="environment_state_agent_pos", max_episode_steps=max_episode_steps)
    return NormalizedAction(KeypointObservation(env))


def make_dream_env(checkpoint=None, device="cpu", max_episode_steps: int = 300) -> gym.Env:
    """The dream env with latent observations and normalised actions (zero real steps)."""
    import hclsm  # noqa: F401

    env = gym.make("HCLSM-Dream-PushT", checkpoint=checkpoint, obs_type="latent", device=device,
                   max_episode_steps=max_episode_steps)
    return NormalizedAction(env)
