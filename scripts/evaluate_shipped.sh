#!/usr/bin/env bash
# A checkpoint's decomposition, prediction, P1 (10 val20 pairs) and short P2 numbers plus the planning
# benchmark, with random and oracle-cem beside it, on this machine's CPU (2 processes at a time).
# README's CPU P1 rows and tiny-model column come from it with checkpoints/hclsm_tiny_cpu.pt.
#   bash scripts/evaluate_shipped.sh [CHECKPOINT]
set -euo pipefail
cd "$(dirname "$0")/.."
CK=${1:-checkpoints/hclsm_default.pt}
PY=.venv/bin/python
export HF_HUB_OFFLINE=1 SDL_AUDIODRIVER=dummy SDL_VIDEODRIVER=dummy OMP_NUM_THREADS=1
R=benchmarks/results
mkdir -p $R
[ -d data/val20 ] || $PY -m hclsm.data.generate --out data/val20 --episodes 20 --episode-len 120 --seed 424242 --workers 1
$PY -m hclsm.eval.decomposition --data data/val20 --checkpoint "$CK" --frames 200 > $R/decomposition.json &
$PY -m hclsm.eval.prediction --data data/val20 --checkpoint "$CK" --starts 60 --val-fraction 0.5 > $R/prediction.json
wait
P1="--protocol p1 --episodes 10 --data data/val20 --samples 64 --iterations 3 --elites 8 --out $R/plan --no-video"
$PY agents/plan_pusht.py $P1 --agent hclsm --checkpoint "$CK" > $R/p1_hclsm.txt 2>/dev/null &
$PY agents/plan_pusht.py $P1 --agent oracle-cem > $R/p1_oracle.txt 2>/dev/null
wait
$PY agents/plan_pusht.py $P1 --agent random > $R/p1_random.txt 2>/dev/null &
$PY agents/plan_pusht.py --protocol p2 --episodes 3 --agent random --out $R/plan --no-video > $R/p2_random.txt 2>/dev/null
wait
$PY agents/plan_pusht.py --protocol p2 --episodes 3 --agent hclsm --checkpoint "$CK" --out $R/plan > $R/p2_hclsm.txt 2>/dev/null &
$PY benchmarks/planning.py --checkpoint "$CK" --repeats 2 --env-steps 200 --vector-envs 64 > /dev/null
wait
tail -n 4 $R/p1_*.txt $R/p2_*.txt
