"""Checkpoints: model + optimiser + config + data stats + RNG, written atomically (temp file, then rename)."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from hclsm.config import HCLSMConfig
from hclsm.data.normalize import ActionNormalizer

FORMAT = "hclsm-checkpoint-v1"
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "hclsm_default.pt"


class CheckpointError(ValueError):
    pass


def save_atomic(obj: dict, path: str | Path) -> None:
    """torch.save to <path>.tmp, fsync, rename: a failed save never replaces a good checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def read(path: str | Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist; train one with `python -m hclsm.pretrain` "
                              f"or omit the path to use the shipped {DEFAULT_CHECKPOINT.name}")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise CheckpointError(f"checkpoint {path} is truncated or not a checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an HCLSM checkpoint (format {ck.get('format') if isinstance(ck, dict) else type(ck)})")
    return ck


def load_model(path: str | Path | None = None, device: str | torch.device = "cpu", preset: str | None = None):
    """Build the model a checkpoint describes and load its weights (EMA-free online weights)."""
    from hclsm.world_model.model import HCLSM

    path = Path(path) if path is not None else DEFAULT_CHECKPOINT
    ck = read(path)
    cfg = HCLSMConfig.from_dict(ck["config"])
    if preset is not None and cfg.preset_name != preset:
        raise CheckpointError(f"{path} holds preset {cfg.preset_name!r}, not {preset!r}")
    model = HCLSM(cfg, ActionNormalizer.from_dict(ck["normalizer"]))
    state = {k: v.float() if v.is_floating_point() else v for k, v in ck["model"].items()}
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise CheckpointError(f"{path} does not match preset {cfg.preset_name!r}: {str(e).splitlines()[0]}") from e
    model.train(False)
    torch.set_flush_denormal(True)  # denormal activations slow CPU inference several-fold (see trainer.py)
    return model.to(device)
