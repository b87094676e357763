#!/usr/bin/env bash
# Downloads the mamba-ssm source release (for its Triton `selective_state_update`, the peer in
# benchmarks/ssm_scan.py) and the two pure-Python packages that module imports into .peer/ (ignored
# by git; name it in the device tool's `carry`). Nothing is compiled: the benchmark imports the one
# Triton module from the unpacked source, so mamba's CUDA extensions are never built or loaded.
# pytest + its two dependencies come along so the CUDA-only tests can run on the device.
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p .peer
PIP=${PIP:-.venv/bin/pip}
MAMBA_SKIP_CUDA_BUILD=TRUE $PIP download "mamba-ssm==2.3.2.post1" --no-deps --no-binary :all: --no-build-isolation -d .peer
$PIP download einops packaging pytest pluggy iniconfig --no-deps --only-binary :all: -d .peer
ls -la .peer
