#!/usr/bin/env bash
cd /work/main && source .venv/bin/activate
export HF_HUB_OFFLINE=1 SDL_AUDIODRIVER=dummy SDL_VIDEODRIVER=dummy OMP_NUM_THREADS=1
for s in 0 2 3 4; do
  for p in val20 val20b; do
    python benchmarks/p1_exported_pairs.py run --pairs runs/p1_pairs_$p.npz --out /tmp/pt4/seed${s}_$p.json -- \
      --seed $s --no-aoti-dynamics --pose-turns 4 --no-video --device cpu > /tmp/pt4/seed${s}_$p.log 2>&1 &
  done
  wait
  echo "seed $s done $(date -u +%H:%M:%S)" >> /tmp/pt4/timeline.txt
done
