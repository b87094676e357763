# this CPU, 2026-12-25, session 50; run with runs/s50/merged.pt, the weights shipped since as checkpoints/hclsm_default.pt (only its fit records differ)
source .venv/bin/activate; export HF_HUB_OFFLINE=1 SDL_AUDIODRIVER=dummy SDL_VIDEODRIVER=dummy OMP_NUM_THREADS=1
O=runs/s50/cpu_eval
for v in val20 val20b; do
  python -m hclsm.eval.decomposition --data data/$v --frames 200 --checkpoint checkpoints/hclsm_default.pt > $O/decomposition_fa2_$v.json 2> $O/decomposition_fa2_$v.log
done
for s in 0 1 2; do for v in val20 val20b; do
  python -m hclsm.eval.prediction --data data/$v --checkpoint checkpoints/hclsm_default.pt --starts 60 --val-fraction 0.5 --seed $s --device cpu > $O/prediction_merged_${v}_s$s.json 2> $O/prediction_merged_${v}_s$s.log
done; done
echo done > $O/DONE
