"""Evaluation metrics against hand-checked values."""

import numpy as np
import pytest
import torch

from hclsm.eval.decomposition import ari, mean_best_overlap, shared_slots


def test_ari_reference_values():
    a = np.array([0, 0, 1, 1, 2, 2])
    assert ari(a, a) == pytest.approx(1.0)
    assert ari(a, np.array([5, 5, 7, 7, 9, 9])) == pytest.approx(1.0)  # label names do not matter
    # the classic example: ARI([0,0,1,1],[0,0,1,2]) = 0.5714...
    assert ari(np.array([0, 0, 1, 1]), np.array([0, 0, 1, 2])) == pytest.approx(4 / 7, abs=1e-6)
    assert ari(np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1])) == pytest.approx(-0.5)


def test_mean_best_overlap():
    t = np.array([1, 1, 2, 2, 0, 0])
    p = np.array([3, 3, 3, 4, 4, 4])
    # object 1: best IoU 2/3 (segment 3); object 2: IoU 1/4 with segment 4 and 1/4 with 3 -> 0.25
    assert mean_best_overlap(t, p, (1, 2)) == pytest.approx((2 / 3 + 0.25) / 2)


def test_shared_slots_names_the_objects_whose_majority_segment_is_the_same():
    names = {1: "goal", 2: "block", 3: "agent"}
    t = np.array([1, 1, 1, 2, 2, 2, 3, 3, 0])
    # the block's pixels go mostly to segment 7, as the goal's do; the agent has its own (9)
    assert shared_slots(t, np.array([7, 7, 8, 7, 7, 9, 9, 9, 9]), names) == ["goal+block"]
    assert shared_slots(t, np.array([7, 7, 7, 8, 8, 8, 8, 8, 7]), names) == ["block+agent"]
    assert shared_slots(t, np.array([1, 1, 1, 2, 2, 2, 3, 3, 3]), names) == []
    assert shared_slots(t[:6], np.full(6, 4), names) == ["goal+block"]  # an absent agent is left out


def test_prediction_probe_and_pose_errors_against_hand_values():
    from hclsm.eval.prediction import _errors, fit_ridge

    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 6))
    w, b = rng.normal(size=(6, 4)), rng.normal(size=4)
    probe = fit_ridge(x, x @ w + b, lam=1e-4)
    z = rng.normal(size=(50, 6))
    assert np.abs(probe(z) - (z @ w + b)).max() < 1e-2  # a linear map is recovered off the training points
    # pose error: position in px, angle wrapped: 350 deg vs 10 deg is 20 deg apart
    pred = np.array([[100.0, 200.0, np.cos(np.radians(350)), np.sin(np.radians(350))]])
    true = np.array([[103.0, 204.0, np.radians(10), 0, 0, 0, 0, 0, 0, 0]])
    pos, ang = _errors(pred, true)
    assert pos[0] == pytest.approx(5.0) and ang[0] == pytest.approx(20.0)


def test_latent_errors_match_slots_and_count_scale():
    """A permuted copy of the posterior set is error 0 (slot order is not identity); twice the posterior is
    error 1 with norm ratio 2."""
    import torch

    from hclsm.eval.prediction import _latent_errors

    post = torch.tensor([[3.0, 0.0, 0.0], [0.0, 4.0, 0.0]])
    r = _latent_errors(post.flip(0), 2 * post, post)
    assert r["latent_err"] == 0.0 and abs(r["latent_copy_err"] - 1.0) < 1e-6
    assert r["latent_norm_ratio"] == 1.0
    r = _latent_errors(2 * post, post, post)
    assert abs(r["latent_norm_ratio"] - 2.0) < 1e-6 and abs(r["latent_err"] - 1.0) < 1e-6


def test_decomposition_reports_its_spread_and_the_frames_where_objects_share_a_slot(dream_checkpoint, tiny_dataset):
    """An untrained model's masks do not separate the objects: every frame scores below 0.5 and has two objects
    in one slot, so the mean over frames without sharing is NaN, not a number from no frames."""
    from hclsm.data.clips import PushTClips
    from hclsm.eval.decomposition import evaluate
    from hclsm.training.checkpoint import load_model

    res = evaluate(load_model(dream_checkpoint), PushTClips.open(tiny_dataset[0]), frames=8)
    assert res["frames"] == 8 and res["frames_fg_ari_below_0.5"] == 8
    assert res["fg_ari_median"] < 0.5 and res["frames_not_sharing"] == 0
    assert np.isnan(res["fg_ari_frames_not_sharing"])
    assert set(res["frames_sharing_a_slot"]) == {"goal+block", "goal+agent", "block+agent"}
    assert max(res["frames_sharing_a_slot"].values()) <= 8 and sum(res["frames_sharing_a_slot"].values()) >= 8


def test_decomposition_scores_attention_maps_on_request_and_names_a_bad_choice(dream_checkpoint, tiny_dataset):
    """masks="attention" labels pixels by slot attention's patch maps, a different labelling from the decoder's
    alpha masks on the same frames; the alive count does not depend on it; an unknown choice is refused by name."""
    from hclsm.data.clips import PushTClips
    from hclsm.eval.decomposition import evaluate, slot_labels
    from hclsm.training.checkpoint import load_model

    model, clips = load_model(dream_checkpoint), PushTClips.open(tiny_dataset[0])
    alpha, attention = (evaluate(model, clips, frames=6, masks=m) for m in ("alpha", "attention"))
    assert alpha["masks"] == "alpha" and attention["masks"] == "attention"
    assert alpha["alive_slots_mean"] == attention["alive_slots_mean"]
    frame = torch.from_numpy(np.array(clips.frames[0])).permute(2, 0, 1)[None, None]
    with torch.no_grad():
        (a, _), (b, _) = slot_labels(model, frame, "alpha"), slot_labels(model, frame, "attention")
    assert a.shape == b.shape == (96 * 96,) and not np.array_equal(a, b)
    # each attention label covers whole 8 x 8 patches: the labelling is constant on every patch
    patches = b.reshape(12, 8, 12, 8)
    assert (patches == patches[:, :1, :, :1]).all()
    # beside it, the true object labels by patch majority, which lose the pixels of the patches' minority objects
    assert 0 < attention["fg_ari_true_labels_by_patch"] < 1 and "fg_ari_true_labels_by_patch" not in alpha
    with pytest.raises(ValueError, match="masks='slots'"):
        evaluate(model, clips, frames=2, masks="slots")


def test_tracked_decomposition_scores_whole_windows_whose_first_frames_are_the_single_frames(dream_checkpoint,
                                                                                           tiny_dataset):
    """--tracked T scores every frame of frames // T windows encoded as observe tracks them: a window's first frame has
    no history, so its labels are the single-frame labels of that frame. A negative window length is refused by name."""
    from hclsm.data.clips import PushTClips
    from hclsm.eval.decomposition import evaluate, scored_frames, slot_labels
    from hclsm.training.checkpoint import load_model

    model, clips = load_model(dream_checkpoint), PushTClips.open(tiny_dataset[0])
    with torch.no_grad():
        rows = list(scored_frames(model, clips, 8, 0, "alpha", 4))
    assert len(rows) == 8
    for first in rows[0], rows[4]:  # each window's first frame
        states = clips.arrays["env_state"]
        row = next(r for r in range(len(states)) if np.array_equal(states[r], first[2]))
        frame = torch.from_numpy(np.array(clips.frames[row])).permute(2, 0, 1)[None, None]
        with torch.no_grad():
            labels, alive = slot_labels(model, frame, "alpha")
        assert np.array_equal(labels, first[0]) and torch.allclose(alive, first[1], atol=1e-5)
    res = evaluate(model, clips, frames=8, tracked=4)
    assert res["frames"] == 8 and res["tracked"] == 4 and 0 <= res["fg_ari"] <= 1
    with pytest.raises(ValueError, match="tracked=-1"):
        evaluate(model, clips, frames=8, tracked=-1)


def test_patch_majority_labels_each_patch_by_its_most_common_object_label():
    """Hand-checked: a 4 x 4 labelling on a 2 x 2 patch grid, background 0: a patch with any object pixel takes its
    most common object label (top left: 2, though 0 covers three of its pixels); one without keeps the background."""
    from hclsm.eval.decomposition import patch_majority

    gt = np.array([[0, 0, 1, 1], [0, 2, 1, 1], [3, 3, 0, 0], [3, 0, 0, 0]])
    assert patch_majority(gt, 2, background=0).tolist() == [[2, 2, 1, 1], [2, 2, 1, 1], [3, 3, 0, 0], [3, 3, 0, 0]]


def test_decomposition_cli_takes_more_slot_iterations_and_refuses_none(dream_checkpoint, tiny_dataset, capsys,
                                                                       tmp_path):
    """--slot-iters overrides the checkpoint's iterations (the alive slots after 6 iterations differ from those
    after the trained count on the same frames); 0 is refused by name before anything loads; --figure draws the
    masks of 4 frames without changing the numbers."""
    import json

    from hclsm.eval import decomposition

    runs = {}
    for it in (None, 6):
        decomposition.main(["--data", str(tiny_dataset[0]), "--checkpoint", str(dream_checkpoint), "--frames", "6",
                            "--device", "cpu", *(["--slot-iters", str(it)] if it else [])])
        runs[it] = json.loads(capsys.readouterr().out)
    assert runs[None]["frames"] == runs[6]["frames"] == 6
    assert runs[None]["fg_ari"] != runs[6]["fg_ari"] or runs[None]["mbo"] != runs[6]["mbo"]
    assert not any(tmp_path.iterdir())
    decomposition.main(["--data", str(tiny_dataset[0]), "--checkpoint", str(dream_checkpoint), "--frames", "6",
                        "--device", "cpu", "--figure", str(tmp_path / "masks.png")])
    assert json.loads(capsys.readouterr().out) == runs[None]  # the figure changes nothing measured
    from PIL import Image

    w, h = Image.open(tmp_path / "masks.png").size
    assert h > 3 * w / 8  # four rows of (2 + n_slots) panels, not one
    with pytest.raises(SystemExit):
        decomposition.main(["--data", "nowhere", "--slot-iters", "0"])
    assert "--slot-iters must be >= 1, got 0" in capsys.readouterr().err


def test_prediction_probe_fit_on_imagined_states_runs_beside_the_posterior_probe(dream_checkpoint, tiny_dataset):
    """Both probe fits give finite errors at every horizon on the same starts (the copy-last column is the same
    for both), and an unknown fit is refused by name."""
    from hclsm.data.clips import PushTClips
    from hclsm.eval.prediction import HORIZONS, evaluate
    from hclsm.training.checkpoint import load_model

    model, clips = load_model(dream_checkpoint), PushTClips.open(tiny_dataset[0])
    train, val = clips.split(0.34, seed=0)
    runs = {fit: evaluate(model, train, val, starts=4, probe_frames=52, probe_fit=fit) for fit in ("posterior", "imagined")}
    for h in ("0", *map(str, HORIZONS)):
        assert all(np.isfinite(r[h]["model_pos"]) for r in runs.values())
    assert runs["posterior"]["25"]["copy_pos"] == runs["imagined"]["25"]["copy_pos"]  # the same starts
    assert runs["posterior"]["25"]["model_pos"] != runs["imagined"]["25"]["model_pos"]  # a different probe
    with pytest.raises(ValueError, match="probe_fit must be 'posterior' or 'imagined', got 'slots'"):
        evaluate(model, train, val, probe_fit="slots")


def test_prediction_cli_seed_redraws_the_probe_frames_and_starts(dream_checkpoint, tiny_dataset, capsys):
    """`--seed` draws other probe frames and validation starts from the same episode split; the same seed gives
    the same numbers (the spread over seeds is how noisy the probe is)."""
    import json

    from hclsm.eval import prediction

    def run(seed):
        prediction.main(["--data", str(tiny_dataset[0]), "--checkpoint", str(dream_checkpoint), "--starts", "4",
                         "--val-fraction", "0.34", "--device", "cpu", "--seed", str(seed)])
        return json.loads(capsys.readouterr().out)

    a, b, c = run(0), run(0), run(1)
    assert a == b
    assert a["25"]["copy_pos"] != c["25"]["copy_pos"]  # other starts
    assert a["0"]["model_pos"] != c["0"]["model_pos"]  # another probe, other starts


def test_probe_ridge_sweep_reproduces_the_evaluations_probe(dream_checkpoint, tiny_dataset, tmp_path):
    """benchmarks/probe_ridge_sweep.py draws what the evaluation draws: its 1e-2 row is `evaluate`'s probe error at
    every horizon; every row is finite, and the JSON holds them all."""
    import json

    from benchmarks import probe_ridge_sweep as sweep
    from hclsm.data.clips import PushTClips
    from hclsm.eval.prediction import evaluate
    from hclsm.training.checkpoint import load_model

    out = tmp_path / "sweep.json"
    rows = sweep.main(["--data", str(tiny_dataset[0]), "--checkpoint", str(dream_checkpoint), "--starts", "4",
                       "--val-fraction", "0.34", "--out", str(out)])
    assert [r["strength"] for r in rows] == list(sweep.STRENGTHS) and json.loads(out.read_text())["rows"] == rows
    assert all(np.isfinite(list(r.values())).all() for r in rows)
    clips = PushTClips.open(tiny_dataset[0])
    ref = evaluate(load_model(dream_checkpoint), *clips.split(0.34, seed=0), starts=4)
    row = rows[list(sweep.STRENGTHS).index(1e-2)]
    for h in ("0", "1", "5", "10", "25"):
        assert row[f"h{h}_px"] == pytest.approx(ref[h]["model_pos"], rel=1e-6), h
