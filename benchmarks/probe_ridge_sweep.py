"""How the 25-step prediction probe's ridge strength trades reading posteriors against reading imagined states.

    python benchmarks/probe_ridge_sweep.py --data data/val20 --checkpoint checkpoints/hclsm_default.pt --out F.json

`hclsm.eval.prediction` fits its ridge probe (strength 1e-2) on training posteriors and reads the states the model
imagines from validation starts. For each strength here: the probe's own error on held-out *posteriors* by 5-fold
cross-validation over the training episodes (what a probe can honestly be tuned on), and its block-position error on
the validation posteriors (h = 0) and on the imagined states 1, 5, 10 and 25 steps ahead. The probe frames, the split
(`--val-fraction`) and the starts are drawn as the evaluation draws them, so the 1e-2 row is its `model_pos`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_json  # noqa: E402

from hclsm.eval.prediction import (  # noqa: E402
    HORIZONS,
    _context_features,
    _errors,
    _imagined_features,
    _target,
    draw_frames,
    fit_ridge,
)

STRENGTHS = (1e-4, 1e-3, 1e-2, 3e-2, 1e-1, 3e-1, 1.0)


def cv_error(x: np.ndarray, states: np.ndarray, episodes: np.ndarray, lam: float, folds: int = 5) -> float:
    """Mean block-position error (px) of the probe on posteriors of training episodes it was not fit on."""
    errs = []
    for held in np.array_split(np.unique(episodes), folds):
        m = np.isin(episodes, held)
        probe = fit_ridge(x[~m], _target(states[~m]), lam)
        errs.append(_errors(probe(x[m]), states[m])[0])
    return float(np.concatenate(errs).mean())


def main(argv=None) -> list[dict]:
    from hclsm.data.clips import PushTClips
    from hclsm.training.checkpoint import load_model

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--starts", type=int, default=60)
    p.add_argument("--val-fraction", type=float, default=0.5)
    p.add_argument("--probe-frames", type=int, default=600)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="JSON of the rows (default: print only)")
    args = p.parse_args(argv)
    model = load_model(args.checkpoint, "cpu")
    clips = PushTClips.open(args.data)
    train, val = clips.split(args.val_fraction, seed=0)
    context, H = 3, max(HORIZONS)
    picks, starts = draw_frames(train, val, context, H, args.probe_frames, args.starts, args.seed)  # the evaluation's
    with torch.no_grad():
        x, states = _context_features(model, train, picks, context)
        xv, sv = _imagined_features(model, val, starts, context, H)
    xv, sv = xv.reshape(len(starts), H + 1, -1), sv.reshape(len(starts), H + 1, -1)
    episodes = np.array([e for e, _ in picks])
    rows = []
    for lam in STRENGTHS:
        probe = fit_ridge(x, _target(states), lam)
        row = {"strength": lam, "cv_posterior_px": cv_error(x, states, episodes, lam)}
        row |= {f"h{h}_px": float(_errors(probe(xv[:, h]), sv[:, h])[0].mean()) for h in (0, *HORIZONS)}
        rows.append(row)
        print("  ".join(f"{k} {v:.4g}" for k, v in row.items()))
    if args.out:
        write_json(args.out, {"args": vars(args), "rows": rows})
    return rows


if __name__ == "__main__":
    main()
