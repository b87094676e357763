#!/bin/bash
# session 41: P1 with the regenerated wall fits (seed 0: a check against session 29), then seeds 5-9 of both
cd /work/main && source .venv/bin/activate
export HF_HUB_OFFLINE=1 SDL_AUDIODRIVER=dummy SDL_VIDEODRIVER=dummy OMP_NUM_THREADS=1
W="--block-dynamics runs/walls/bd_walls_s0.pt,runs/walls/bd_walls_s1.pt,runs/walls/bd_walls_s2.pt"
one() {  # label, seed, extra args
  for P in val20 val20b; do
    python benchmarks/p1_exported_pairs.py run --pairs runs/p1_pairs_$P.npz --out runs/p1w/$1_s$2_$P.json -- \
      --seed $2 --no-aoti-dynamics --no-video --device cpu $3 > runs/p1w/$1_s$2_$P.log 2>&1 &
  done
  wait
  date
}
date
one walls 0 "$W"
for S in 5 6 7 8 9; do one default $S ""; one walls $S "$W"; done
echo DONE
