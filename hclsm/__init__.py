"""HCLSM: Hierarchical Causal Latent State Machine world model for PushT."""

import gymnasium as _gym

from hclsm.config import HCLSMConfig

if "HCLSM-Dream-PushT" not in _gym.registry:
    _gym.register(
        "HCLSM-Dream-PushT",
        entry_point="hclsm.envs.dream:HCLSMDreamEnv",
        vector_entry_point="hclsm.envs.dream:HCLSMDreamVectorEnv",
        max_episode_steps=300,
    )

__version__ = "0.1.0"


def __getattr__(name):  # lazy: `import hclsm` stays light; torch-heavy pieces load on first use
    if name == "HCLSM":
        from hclsm.world_model.model import HCLSM

        return HCLSM
    if name == "load_pretrained":
        from hclsm.training.checkpoint import load_model

        return load_model
    raise AttributeError(name)


__all__ = ["HCLSM", "HCLSMConfig", "load_pretrained"]
