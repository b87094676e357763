"""Checkpoints: model + optimiser + config + data stats + RNG, written atomically (temp file, then rename)."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from hclsm.atomic import written_atomically
from hclsm.config import HCLSMConfig
from hclsm.data.normalize import ActionNormalizer

FORMAT = "hclsm-checkpoint-v1"
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "hclsm_default.pt"


class CheckpointError(ValueError):
    pass


def save_atomic(obj: dict, path: str | Path) -> None:
    """torch.save to <path>.tmp, fsync, rename: a failed save never replaces a good checkpoint."""
    path = Path(path)
    with written_atomically(path, path.name + ".tmp") as tmp, open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())


def load_tagged(path: Path, fmt: str, what: str, make_hint: str, wrong_hint: str = "") -> dict:
    """The dict a torch file written with {"format": fmt, ...} holds (HCLSM checkpoints, the state reader,
    the block dynamics); CheckpointError naming `what` and the fix when the file is missing
    (make_hint: how to make one), truncated, or of another kind (wrong_hint: where such a file goes)."""
    if not path.exists():
        raise CheckpointError(f"{what} {path} does not exist; {make_hint}")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise CheckpointError(f"{what} {path} is truncated or not a file torch can read ({type(e).__name__})") from e
    if not isinstance(ck, dict) or ck.get("format") != fmt:
        raise CheckpointError(f"{path} is not a {what} file (expected format {fmt!r}){wrong_hint}")
    return ck


def save_fitted(model, path: str | Path, fmt: str, record: dict, half: bool = False) -> None:
    """A small model beside the world model (state reader, pose refiner, block dynamics), its dataclass config
    (`model.cfg`) and its `fit` record, as {"format": fmt, ...} (temp file, then rename); half: fp16 weights."""
    from dataclasses import asdict

    weights = model.state_dict()
    if half:
        weights = {k: v.half() if v.is_floating_point() else v for k, v in weights.items()}
    save_atomic({"format": fmt, "config": asdict(model.cfg), "model": weights, "fit": record}, path)


def load_fitted(path: str | Path, fmt: str, what: str, make_hint: str, build, device="cpu", wrong_hint: str = ""):
    """What save_fitted wrote: build(**config) with the file's weights (cast to the module's dtypes), its `fit`
    record as .fit_record, frozen, in eval mode, on `device`; CheckpointError as load_tagged's."""
    ck = load_tagged(Path(path), fmt, what, make_hint, wrong_hint)
    model = build(**ck["config"])
    model.load_state_dict(ck["model"])
    model.fit_record = ck.get("fit", {})
    return model.train(False).requires_grad_(False).to(device)


# The modules that make a model's slots from frames and draw them back: what a decoder distilled on its slots (the
# frame decoder) imitates. A refit of the dynamics or of the heads (fit_dynamics, fit_heads) leaves them as they were.
SLOT_SPACE = ("perception", "slot_attention", "decoder")


def model_fingerprint(model: torch.nn.Module, modules: tuple[str, ...] | None = None) -> str:
    """16 hex digits of a hash of every parameter and buffer (names, shapes, values), or of those of the named
    top-level modules only. Equal for the same weights on any device."""
    import hashlib

    h = hashlib.sha1()
    for name, t in sorted(model.state_dict().items()):
        if modules is not None and name.split(".")[0] not in modules:
            continue
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def slot_space_fingerprint(model: torch.nn.Module) -> str:
    """`model_fingerprint` of the SLOT_SPACE modules: which trained model's slots a frame decoder was distilled on."""
    return model_fingerprint(model, SLOT_SPACE)


def read(path: str | Path) -> dict:
    return load_tagged(Path(path), FORMAT, "HCLSM checkpoint", f"train one with `python -m hclsm.pretrain` or omit "
                       f"the path to use the shipped {DEFAULT_CHECKPOINT.name}")


def load_weights(model, state: dict, error: str) -> None:
    """Load a checkpoint's weights (bf16-saved tensors back to fp32); a mismatch raises CheckpointError
    starting with `error`, followed by PyTorch's first line (which keys or shapes differ)."""
    try:
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    except RuntimeError as e:
        raise CheckpointError(f"{error}: {str(e).splitlines()[0]}") from e


def build_model(ck: dict, path: str | Path, device: str | torch.device = "cpu", preset: str | None = None):
    """The model a checkpoint dict (from `read(path)`) describes, with its weights, in eval mode on `device`."""
    from hclsm.world_model.model import HCLSM

    cfg = HCLSMConfig.from_dict(ck["config"])
    if preset is not None and cfg.preset_name != preset:
        raise CheckpointError(f"{path} holds preset {cfg.preset_name!r}, not {preset!r}")
    model = HCLSM(cfg, ActionNormalizer.from_dict(ck["normalizer"]))
    load_weights(model, ck["model"], f"{path} does not match preset {cfg.preset_name!r}")
    model.train(False)
    torch.set_flush_denormal(True)  # denormal activations slow CPU inference several-fold (see trainer.py)
    return model.to(device)


def load_model(path: str | Path | None = None, device: str | torch.device = "cpu", preset: str | None = None):
    """Build the model a checkpoint describes and load its weights (EMA-free online weights)."""
    path = Path(path) if path is not None else DEFAULT_CHECKPOINT
    return build_model(read(path), path, device, preset)
