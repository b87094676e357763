"""AOTInductor packages of small fixed-shape modules, built once per machine and cached on disk.

What a CPU step that runs a few hundred times per second needs: `torch.export` the module at its call's shapes and
build it with AOTInductor (weights frozen into the code, small matmuls as autotuned C++ micro-GEMMs: AOTI_CONFIGS),
so a call runs the kernels with no Dynamo guards and no Python wrapper around them. Used by the dream env's
`compile="aoti"` (hclsm.envs.dream) and the block dynamics' `aoti_step` (hclsm.world_model.block_dynamics).
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

import torch
from torch import nn

from hclsm.atomic import written_atomically

# Frozen weights (constants in the code, prepacked for oneDNN), and inductor's own C++ micro-GEMMs where its
# autotuning times them faster than the library's: at the dream env's batch of one the step's ~40 small matmuls
# (6 slots x 128 wide) took 40-100 us each through oneDNN and 2-50 us as micro-GEMMs, 0.71 against 1.71 ms for the
# whole step on this project's CPU (session 30). The autotuning makes a build take minutes there, once per cache.
AOTI_CONFIGS = {"freezing": True, "max_autotune": True, "max_autotune_gemm_backends": "CPP,ATEN"}


def default_aoti_cache() -> Path:
    """$HCLSM_CACHE/aoti, else ~/.cache/hclsm/aoti."""
    return Path(os.environ.get("HCLSM_CACHE", Path.home() / ".cache" / "hclsm")) / "aoti"


def aoti_package(module: nn.Module, args: tuple, cache: Path, name: str):
    """`module` at `args`' shapes, exported and built by AOTInductor (AOTI_CONFIGS), loaded from `cache` when an
    identical build is there, else built and stored (temp file, then rename, so an interrupted build leaves nothing).
    Identical: the same exported graph (so a change to the code it traces builds anew), weights, build options and
    torch version. -> a callable on tensors shaped as `args`."""
    from hclsm.training.checkpoint import model_fingerprint

    with torch.no_grad():
        exported = torch.export.export(module.eval(), args)  # seconds; the build is minutes
    key = hashlib.sha1(repr((exported.graph_module.code, model_fingerprint(module), sorted(AOTI_CONFIGS.items()),
                             torch.__version__)).encode()).hexdigest()[:16]
    path = Path(cache) / f"{name}_{key}.pt2"
    if not path.is_file():
        print(f"hclsm: building the AOTInductor package {path} (a minute or more, once per weights and shape)",
              file=sys.stderr, flush=True)
        # AOTInductor wants a package name ending in .pt2
        with written_atomically(path, f".{path.stem}.{os.getpid()}.tmp.pt2") as tmp, torch.no_grad():
            torch._inductor.aoti_compile_and_package(exported, package_path=str(tmp),
                                                     inductor_configs=dict(AOTI_CONFIGS))  # it adds to the dict
    return torch._inductor.aoti_load_package(str(path))
