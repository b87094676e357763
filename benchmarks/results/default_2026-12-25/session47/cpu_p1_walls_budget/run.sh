#!/bin/bash
# session 47: P1 with session 41's wall-aware fits under today's default (budget cost, replan every 2 steps)
cd /work/main && source .venv/bin/activate
export HF_HUB_OFFLINE=1 SDL_AUDIODRIVER=dummy SDL_VIDEODRIVER=dummy OMP_NUM_THREADS=1
W="--block-dynamics runs/walls/bd_walls_s0.pt,runs/walls/bd_walls_s1.pt,runs/walls/bd_walls_s2.pt"
for S in $SEEDS; do
  for P in val20 val20b; do
    python benchmarks/p1_exported_pairs.py run --pairs runs/p1_pairs_$P.npz --out runs/p1w/walls_s${S}_$P.json -- \
      --seed $S --no-aoti-dynamics --no-video --device cpu $W > runs/p1w/walls_s${S}_$P.log 2>&1 &
  done
done
wait
date
echo DONE
