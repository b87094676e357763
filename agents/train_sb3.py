"""Stable-baselines3 PPO/SAC baselines, in the real simulator or only inside HCLSM-Dream-PushT.

    python agents/train_sb3.py --algo ppo --env real  --steps 1000000 --out runs/sb3_ppo_real
    python agents/train_sb3.py --algo sac --env dream --steps 200000  --out runs/sb3_sac_dream

`real`: gym_pusht with keypoint + agent observations (state, not pixels) and actions in [-1, 1].
`dream`: the same algorithm on the learned env's latent observations: zero real env steps.
Either policy is evaluated with the shared harness:
    python agents/plan_pusht.py --agent sb3:runs/sb3_ppo_real/policy.zip
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


def train(algo: str, env_kind: str, steps: int, out: str | Path, n_envs: int = 4, seed: int = 0,
          checkpoint: str | None = None, device: str = "cpu", progress: bool = True) -> Path:
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import CheckpointCallback
    from stable_baselines3.common.env_util import make_vec_env

    from hclsm.envs.wrappers import make_dream_env, make_real_env

    if algo not in ("ppo", "sac"):
        raise ValueError(f"--algo must be ppo or sac, got {algo!r}")
    if env_kind not in ("real", "dream"):
        raise ValueError(f"--env must be real or dream, got {env_kind!r}")
    if steps < 1:
        raise ValueError(f"--steps must be >= 1, got {steps}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if env_kind == "real":
        venv = make_vec_env(make_real_env, n_envs=n_envs, seed=seed)
    else:
        venv = make_vec_env(lambda: make_dream_env(checkpoint, device), n_envs=n_envs, seed=seed)
    cls = PPO if algo == "ppo" else SAC
    kw = dict(n_steps=max(8, min(512, steps // n_envs)), batch_size=64) if algo == "ppo" else dict(learning_starts=min(1000, steps // 2))
    model = cls("MlpPolicy", venv, seed=seed, verbose=0, tensorboard_log=str(out / "tb"), device="cpu", **kw)
    t0 = time.perf_counter()
    cb = CheckpointCallback(save_freq=max(1, 100_000 // n_envs), save_path=str(out / "checkpoints"), name_prefix=algo)
    model.learn(total_timesteps=steps, callback=cb, progress_bar=progress)
    model.save(out / "policy.zip")
    meta = {"algo": algo, "env": env_kind, "obs": "keypoints" if env_kind == "real" else "latent",
            "checkpoint": checkpoint, "steps": steps, "real_env_steps": steps if env_kind == "real" else 0,
            "wall_s": time.perf_counter() - t0, "n_envs": n_envs, "seed": seed, "date": time.strftime("%Y-%m-%d")}
    (out / "policy.json").write_text(json.dumps(meta, indent=2))
    return out / "policy.zip"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algo", choices=("ppo", "sac"), default="ppo")
    p.add_argument("--env", choices=("real", "dream"), default="real")
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--out", required=True)
    p.add_argument("--n-envs", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint", default=None, help="dream: world-model checkpoint (default: shipped)")
    p.add_argument("--device", default="cpu", help="dream: device of the world model")
    args = p.parse_args(argv)
    path = train(args.algo, args.env, args.steps, args.out, args.n_envs, args.seed, args.checkpoint, args.device)
    print(f"saved {path}; evaluate with: python agents/plan_pusht.py --agent sb3:{path}")


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    main()
