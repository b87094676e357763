#!/usr/bin/env bash
# The states-only datasets that session 20's block-dynamics fits train on (checkpoints/MODEL_CARD.md), written
# into DIR: the shipped fits' base data (81,000 steps), their near-goal pushes (191,000) and 2,000 more
# episodes of the generator's policies (300,000), plus data/val20's states for the held-out errors. Skips a
# dataset that is already there. The generator seeds each episode, so WORKERS does not change the data.
#   bash scripts/block_fit_data.sh DIR [WORKERS]
set -euo pipefail
DIR=${1:?usage: block_fit_data.sh DIR [WORKERS]}; W=${2:-2}
PY=${PYTHON:-python3}
MIX=explore=0.2,pusher=0.4,random=0.1,blocks=0.3
gen() {  # NAME ARGS...: one dataset, unless DIR/NAME exists
  local name=$1; shift
  [ -d "$DIR/$name" ] || "$PY" -m hclsm.data.generate --no-images --workers "$W" --out "$DIR/$name" "$@" 2>&1 | grep wrote
}
gen sim_cpu_s --episodes 120 --episode-len 150
gen sim_blocks_s --episodes 120 --episode-len 150 --policy-mix explore=0.3,pusher=0.35,random=0.1,blocks=0.25
gen sim_push_s --episodes 300 --episode-len 150 --seed 9090 --policy-mix $MIX
gen finepush_s --episodes 1200 --episode-len 50 --seed 2718 --policy-mix finepush=1
gen finepush2_s --episodes 3000 --episode-len 50 --seed 31415 --policy-mix finepush=1
gen states_2000 --episodes 2000 --episode-len 150 --seed 31337 --policy-mix $MIX
gen val20_s --episodes 20 --episode-len 120 --seed 424242
