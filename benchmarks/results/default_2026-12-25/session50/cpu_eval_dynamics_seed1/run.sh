# this CPU, 2026-12-25, session 50: the second dynamics refit's two fits (H100, seed-1 data), 25-step prediction over probe seeds 0-2
# usage: bash run.sh fit_0|fit_1, the files of ../h100_dynamics_seed1 (not kept), copied to runs/s50/h100b/
source .venv/bin/activate; export HF_HUB_OFFLINE=1 SDL_AUDIODRIVER=dummy SDL_VIDEODRIVER=dummy OMP_NUM_THREADS=1
O=runs/s50/cpu_eval2; F=$1
for s in 0 1 2; do for v in val20 val20b; do
  python -m hclsm.eval.prediction --data data/$v --checkpoint runs/s50/h100b/$F.pt --starts 60 --val-fraction 0.5 --seed $s --device cpu > $O/prediction_${F}_${v}_s$s.json 2> $O/prediction_${F}_${v}_s$s.log
done; done
echo done > $O/DONE_$F
