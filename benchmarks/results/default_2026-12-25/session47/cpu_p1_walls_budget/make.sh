#!/bin/bash
# session 41: session 28's wall fits, regenerated (MODEL_CARD's data commands, one worker each), then fitted
set -e
cd /work/main && source .venv/bin/activate
export HF_HUB_OFFLINE=1 SDL_AUDIODRIVER=dummy SDL_VIDEODRIVER=dummy OMP_NUM_THREADS=1
G="python -m hclsm.data.generate --episode-len 150 --no-images"
date
$G --out data/sim_cpu_s --episodes 120 --workers 1 > runs/walls/g1.log 2>&1 &
$G --out data/sim_blocks_s --episodes 120 --workers 1 --policy-mix explore=0.3,pusher=0.35,random=0.1,blocks=0.25 > runs/walls/g2.log 2>&1 &
wait
$G --out data/sim_push_s --episodes 300 --seed 9090 --workers 1 --policy-mix explore=0.2,pusher=0.4,random=0.1,blocks=0.3 > runs/walls/g3.log 2>&1 &
python -m hclsm.data.generate --out data/finepush_s --episodes 1200 --episode-len 50 --seed 2718 --workers 1 --no-images --policy-mix finepush=1 > runs/walls/g4.log 2>&1 &
wait
python -m hclsm.data.generate --out data/finepush2_s --episodes 3000 --episode-len 50 --seed 31415 --workers 1 --no-images --policy-mix finepush=1 > runs/walls/g5.log 2>&1
date
F="python -m hclsm.training.fit_block_dynamics --data data/sim_cpu_s data/sim_blocks_s data/sim_push_s data/finepush_s data/finepush2_s --val-data data/val20 --steps 6000 --walls"
$F --seed 0 --out runs/walls/bd_walls_s0.pt > runs/walls/f0.log 2>&1 &
$F --seed 1 --out runs/walls/bd_walls_s1.pt > runs/walls/f1.log 2>&1 &
wait
$F --seed 2 --out runs/walls/bd_walls_s2.pt > runs/walls/f2.log 2>&1
date
echo DONE
