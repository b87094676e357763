"""Pretraining on a tiny generated dataset: it learns, resumes bit for bit, and checkpoints fail safely."""

import shutil

import numpy as np
import pytest
import torch

from hclsm.config import HCLSMConfig
from hclsm.data.clips import PushTClips
from hclsm.training import checkpoint as ckpt
from hclsm.training.trainer import Trainer

CFG = HCLSMConfig.preset("tiny")


def _splits(root, clip_len=CFG.clip_len):
    return PushTClips.open(root, clip_len=clip_len).split(0.34, seed=0)


@pytest.mark.xdist_group("tiny_run")
def test_tiny_preset_learns_on_generated_data(tiny_run):
    before, res, train = tiny_run
    after = res.val_log[-1]
    # Held-out reconstruction and one-step prediction both fall by more than 3x in 45 CPU steps (about 1 min).
    assert after["recon"] < before["recon"] / 3, (before, after)
    assert after["pred_recon"] < before["pred_recon"] / 3, (before, after)
    assert res.nonfinite_steps == 0
    for f in ("last.pt", "model.pt", "train_log.csv", "val_log.csv", "loss_curves.png", "slot_masks.png"):
        assert (res.run_dir / f).exists(), f
    m = ckpt.load_model(res.run_dir / "model.pt")
    assert m.cfg == CFG and m.normalizer == train.normalizer


def test_resume_continues_bit_for_bit(tiny_dataset, tmp_path):
    root, _ = tiny_dataset
    train, val = _splits(root)
    kw = dict(steps=6, val_every=100, ckpt_every=100, progress=False)
    a = Trainer(CFG, train, val, tmp_path / "a", **kw)
    a.fit()
    b = Trainer(CFG, train, val, tmp_path / "b", **kw)
    for _ in range(2):
        b.train_step()
    b.fit(pause_after_s=0.0)  # --pause-after-s: one more step, then a resumable checkpoint
    assert b.step == 3 and (tmp_path / "b" / "model.pt").exists()
    del b
    c = Trainer.resume(tmp_path / "b", train, val, val_every=100, ckpt_every=100, progress=False)
    assert c.step == 3
    c.fit()
    for (n, pa), pc in zip(a.model.state_dict().items(), c.model.state_dict().values(), strict=True):
        assert torch.equal(pa, pc), n
    assert [r["total"] for r in a.train_log] == [r["total"] for r in c.train_log]


def test_checkpoint_errors_and_atomic_save(tiny_dataset, tmp_path, monkeypatch):
    root, _ = tiny_dataset
    train, val = _splits(root)
    tr = Trainer(CFG, train, val, tmp_path / "run", steps=1, progress=False)
    good = tr.export(tmp_path / "model.pt")
    with pytest.raises(ckpt.CheckpointError, match="does not exist"):
        ckpt.load_model(tmp_path / "missing.pt")
    with pytest.raises(ckpt.CheckpointError, match="preset 'tiny', not 'small'"):
        ckpt.load_model(good, preset="small")
    cut = tmp_path / "cut.pt"
    cut.write_bytes(good.read_bytes()[:1000])
    with pytest.raises(ckpt.CheckpointError, match="truncated"):
        ckpt.load_model(cut)
    other = torch.load(good, weights_only=False)
    other["config"] = HCLSMConfig.preset("small").to_dict()
    torch.save(other, tmp_path / "other.pt")
    with pytest.raises(ckpt.CheckpointError, match="does not match preset 'small'"):
        ckpt.load_model(tmp_path / "other.pt")
    # a save that fails half-way leaves the good checkpoint untouched and no temp file behind
    before = good.read_bytes()

    def broken_save(obj, f):
        f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        tr.export(good)
    assert good.read_bytes() == before
    assert not list(tmp_path.glob("*.tmp"))


def test_pretrain_cli_reports_bad_data_and_resume(tmp_path, tiny_dataset):
    from hclsm import pretrain

    with pytest.raises(SystemExit, match="does not exist"):
        pretrain.main(["--data", str(tmp_path / "none"), "--out", str(tmp_path / "r"), "--preset", "tiny"])
    root, _ = tiny_dataset
    out = tmp_path / "cli"
    pretrain.main(["--data", str(root), "--out", str(out), "--preset", "tiny", "--steps", "2", "--val-every", "2"])
    shutil.copy(out / "last.pt", tmp_path / "keep.pt")
    pretrain.main(["--resume", str(out), "--steps", "3", "--val-every", "3"])
    assert torch.load(out / "last.pt", weights_only=False)["step"] == 3

    # --init fine-tunes from a checkpoint's weights (one warm-up step moves them by ~lr; the NOTEARS multipliers
    # are the trainer's own state), with the checkpoint's preset and the --set overrides
    ft = tmp_path / "ft"
    pretrain.main(["--data", str(root), "--out", str(ft), "--init", str(out / "model.pt"), "--steps", "1",
                   "--val-every", "1", "--set", "w_imagined_heads=1.0"])
    src = torch.load(out / "model.pt", weights_only=False)
    ck = torch.load(ft / "last.pt", weights_only=False)
    assert ck["step"] == 1 and ck["config"]["w_imagined_heads"] == 1.0 and ck["config"]["preset_name"] == "tiny"
    moved = [k for k, v in src["model"].items() if v.is_floating_point() and not k.endswith((".alpha", ".rho"))
             and not torch.allclose(v.float(), ck["model"][k].float(), atol=1e-2)]
    assert not moved, f"one fine-tuning step moved {moved[:3]} far from the initial weights"
    small = tmp_path / "small.pt"  # weights of another preset are refused by name
    cfg_small = dict(src, config=dict(src["config"], d_slot=64))
    torch.save(cfg_small, small)
    with pytest.raises(SystemExit, match="do not fit preset"):
        pretrain.main(["--data", str(root), "--out", str(tmp_path / "bad"), "--init", str(small), "--steps", "1"])


def test_time_budget_ignores_one_off_startup_costs(tiny_dataset, tmp_path, monkeypatch):
    """A fake clock: every loss evaluation takes 0.1 s and the very first one 20 s more (CUDA context,
    Triton JIT). A 30 s budget leaves 5.3 s after step 30 (20 + 3.0 + two 0.1 s probes = 23.2 s spent),
    i.e. 53 more steps: 83 in all (timing the first 30 steps instead would have stopped at ~37)."""
    import hclsm.training.trainer as trainer_mod
    import hclsm.world_model.losses as losses_mod

    clock, real = {"t": 0.0, "calls": 0}, losses_mod.compute_losses

    def fake_losses(*a, **k):
        clock["t"] += 0.1 + (20.0 if clock["calls"] == 0 else 0.0)
        clock["calls"] += 1
        return real(*a, **k)

    monkeypatch.setattr(trainer_mod, "compute_losses", fake_losses)  # rate_probe, validate
    monkeypatch.setattr(losses_mod, "compute_losses", fake_losses)  # HCLSM.forward (train steps)
    monkeypatch.setattr(trainer_mod.time, "perf_counter", lambda: clock["t"])
    cfg = CFG.replace(batch_size=2, clip_len=4)
    train, val = _splits(tiny_dataset[0], clip_len=4)
    tr = Trainer(cfg, train, val, tmp_path / "run", steps=10_000, time_budget_s=30.0, val_every=10_000,
                 ckpt_every=10_000, progress=False, val_batches=1)
    res = tr.fit()
    assert tr.steps in (82, 83) and res.step == tr.steps, tr.steps  # 82: 5.3 / 0.1 rounds down in floats


def _refit(main, tiny_run, tiny_dataset, out, *options):
    """A refit CLI's `main` on the tiny run's model: --out equal to --checkpoint is refused, then the refit is run with
    `options` -> (the input checkpoint dict, the written one)."""
    src = tiny_run[1].run_dir / "model.pt"
    with pytest.raises(SystemExit, match="must differ"):
        main(["--checkpoint", str(src), "--data", str(tiny_dataset[0]), "--out", str(src)])
    main(["--checkpoint", str(src), "--data", str(tiny_dataset[0]), "--out", str(out), *options, "--device", "cpu"])
    return torch.load(src, weights_only=False), torch.load(out, weights_only=False)


@pytest.mark.xdist_group("tiny_run")
def test_fit_heads_lowers_head_errors_and_changes_only_the_heads(tiny_run, tiny_dataset, tmp_path):
    from hclsm.training import fit_heads

    a, b = _refit(fit_heads.main, tiny_run, tiny_dataset, tmp_path / "heads.pt", "--starts", "80", "--horizon", "5",
                  "--steps", "400")
    changed = {k.split(".")[0] for k in a["model"] if not torch.equal(a["model"][k], b["model"][k])}
    assert changed == set(fit_heads.HEADS)
    fit = b["head_fit"]
    # on the states it was fit to (averaged over horizons 0..5); held-out gains need more than 6 episodes
    # (checkpoints/MODEL_CARD.md has them for the small model). Since the open-loop term trains imagined slots
    # (w_rollout_jepa=1, 2026-12-15) the heads start closer on imagined states: block 115 -> 106 px here
    for k in ("agent_px", "block_px"):
        assert np.mean(fit["fit_after"][k]) < 0.95 * np.mean(fit["fit_before"][k]), (k, fit)
    assert len(fit["held_out_after"]["agent_px"]) == 6


def test_train_modules_trains_only_the_named_modules_and_names_unknown_ones(tiny_dataset, tmp_path):
    root, _ = tiny_dataset
    train, val = _splits(root)
    cfg = CFG.replace(train_modules="decoder", stage1_fraction=0.5)
    tr = Trainer(cfg, train, val, tmp_path / "run", steps=4, progress=False)
    start = {k: v.clone() for k, v in tr.model.state_dict().items()}
    tr.fit()
    changed = {k.split(".")[0] for k, v in tr.model.state_dict().items() if not torch.equal(v, start[k])}
    assert changed == {"decoder"}, changed
    with pytest.raises(ValueError, match=r"\['decodr'\].*choose from"):
        Trainer(CFG.replace(train_modules="decoder, decodr"), train, val, tmp_path / "bad", steps=1, progress=False)


@pytest.mark.xdist_group("tiny_run")
def test_fit_existence_fits_the_needed_slots_and_changes_only_the_existence_head(tiny_run, tiny_dataset, tmp_path):
    from hclsm.training import fit_existence

    bad = tmp_path / "bad.pt"
    with pytest.raises(SystemExit, match=r"--rounds must be >= 1 .* got 3, 0 and 3"):
        fit_existence.main(["--checkpoint", str(tiny_run[1].run_dir / "model.pt"), "--data", str(tiny_dataset[0]),
                            "--out", str(bad), "--context", "3", "--horizon", "3", "--rounds", "0"])
    assert not bad.exists()
    a, b = _refit(fit_existence.main, tiny_run, tiny_dataset, tmp_path / "exist.pt", "--starts", "24", "--context", "3",
                  "--horizon", "3", "--steps", "300")
    changed = {k for k in a["model"] if not torch.equal(a["model"][k], b["model"][k])}
    assert changed and all(k.startswith("slot_attention.exist.") for k in changed), changed
    fit = b["existence_fit"]
    # the head learns the targets of the states it was fit on (this tiny model: 75% -> 83% of slots agree, alive
    # 4.0 -> 3.2 a state against 3.0 needed; the shipped model's held-out numbers are in checkpoints/MODEL_CARD.md)
    before, after = fit["fit_before"], fit["fit_after"]
    assert after["agree"] > before["agree"] + 0.04, fit
    assert abs(after["alive_mean"] - after["needed_mean"]) < 0.5 * abs(before["alive_mean"] - before["needed_mean"])


@pytest.mark.xdist_group("tiny_run")
def test_fit_decoder_adds_slot_frames_fits_only_the_decoder_and_refuses_bad_input(tiny_run, tiny_dataset, tmp_path):
    from hclsm.training import fit_decoder
    from hclsm.world_model.losses import frame_pose_loss

    src, bad = tiny_run[1].run_dir / "model.pt", tmp_path / "bad.pt"
    for options, error in ((["--steps", "0", "--batch", "-1"], r"--steps 0, --batch -1: must be >= 1"),
                           (["--frame-pose-weight", "1"],
                            r"--frame-pose-weight 1.0: .* only with a decoder that has slot frames"),
                           (["--frame-mlp", "8"], r"--frame-mlp 8: .* only with slot frames \(add --slot-frames\)"),
                           (["--w-foreground", "-1"], r"--w-foreground -1.0: must be >= 0"),
                           (["--w-colour", "-0.5"], r"--w-colour -0.5: must be >= 0")):
        with pytest.raises(SystemExit, match=error):
            fit_decoder.main(["--checkpoint", str(src), "--data", str(tiny_dataset[0]), "--out", str(bad), *options])
    assert not bad.exists()
    out = tmp_path / "dec.pt"
    a, b = _refit(fit_decoder.main, tiny_run, tiny_dataset, out, "--slot-frames", "--frame-pose-weight", "1",
                  "--frame-mlp", "8", "--frame-pose-slots", "block",
                  "--starts", "16", "--context", "3", "--steps", "150", "--batch", "8", "--eval-frames", "8",
                  "--eval-every", "150")
    new = set(b["model"]) - set(a["model"])
    assert new and all(k.startswith(("decoder.frame.", "decoder.frame_in.", "decoder.frame_mlp")) for k in new), new
    assert any(k.startswith("decoder.frame_mlp.") for k in new) and b["config"]["dec_frame_mlp"] == 8
    changed = {k for k in a["model"] if not torch.equal(a["model"][k], b["model"][k])}
    assert changed and all(k.startswith("decoder.") for k in changed), changed
    assert b["config"]["dec_slot_frames"] and not a["config"]["dec_slot_frames"]
    fit = b["decoder_fit"]
    # the held-out reconstruction error falls (this tiny model: 0.062 -> 0.042); FG-ARI is recorded both times
    assert fit["held_out_after"]["recon"] < 0.9 * fit["held_out_before"]["recon"], fit
    assert {"fg_ari", "alive_slots_mean"} <= set(fit["held_out_after"])
    # the frames of the slots that paint the block learn its pose on the frames fit on: against the same new layers at
    # their start (fit_decoder seeds them). Not on held-out frames: this tiny data holds out one or two episodes and
    # its model does not decompose, so the held-out pose loss rose or fell with the layers' random start.
    from hclsm.data.clips import PushTClips
    from hclsm.training.checkpoint import load_model

    train, _ = PushTClips.open(tiny_dataset[0]).split(0.1, seed=0)
    start = load_model(src, "cpu")
    torch.manual_seed(0)
    fit_decoder.with_slot_frames(start, 8)

    def block_pose_loss(model):
        slots, alive, _, poses, cells = fit_decoder.collect(model, train, 16, 3, seed=0)
        with torch.no_grad():
            masks = model.decoder(slots, alive)[1]
            return frame_pose_loss(model.decoder, slots, poses, fit_decoder.block_slot_weights(masks, cells)).item()

    before_pose, after_pose = block_pose_loss(start), block_pose_loss(load_model(out, "cpu"))
    assert after_pose < 0.85 * before_pose, (before_pose, after_pose)
    last = fit["history"][-1]
    assert fit["frame_pose_slots"] == "block" and fit["frame_mlp"] == 8 and fit["w_colour"] == 0.0
    # --w-colour: in fewer steps the held-out colour spread falls below what the fit without it reached
    _, c = _refit(fit_decoder.main, tiny_run, tiny_dataset, tmp_path / "colour.pt", "--w-colour", "1",
                  "--starts", "16", "--context", "3", "--steps", "60", "--batch", "8", "--eval-frames", "8",
                  "--eval-every", "60")
    spread = [h["colour_spread"] for h in c["decoder_fit"]["history"]]
    assert c["decoder_fit"]["w_colour"] == 1.0 and spread[-1] < 0.5 * min(spread[0], last["colour_spread"]), (
        spread, last["colour_spread"])
    with pytest.raises(SystemExit, match="has slot frames already"):
        fit_decoder.main(["--checkpoint", str(out), "--data", str(tiny_dataset[0]), "--out", str(bad), "--slot-frames"])
    assert not bad.exists()


def test_compiled_pixel_layers_train_like_eager_ones_and_save_the_same_checkpoint(tiny_dataset, tmp_path):
    """`pretrain --compile` (Trainer(compile=backend), HCLSM.compile_pixels): the same losses step for step as an
    eager run from the same seed, the compiler really called, and a checkpoint with the eager run's keys (in place,
    so a compiled run resumes and exports like any other)."""
    from torch._dynamo.testing import CompileCounterWithBackend

    root, _ = tiny_dataset
    train, val = _splits(root)
    kw = dict(steps=3, val_every=100, ckpt_every=100, progress=False)
    eager = Trainer(CFG, train, val, tmp_path / "eager", **kw)
    rows = [eager.train_step() for _ in range(3)]  # before the second Trainer re-seeds torch's global RNG
    counter = CompileCounterWithBackend("aot_eager")
    compiled = Trainer(CFG, train, val, tmp_path / "compiled", compile=counter, **kw)
    for a in rows:
        b = compiled.train_step()
        assert b["total"] == pytest.approx(a["total"], rel=1e-4), (a, b)
    assert counter.frame_count >= 3  # perception, slot attention and decoder each traced
    assert list(compiled.state_dict()["model"]) == list(eager.state_dict()["model"])
    assert not any("_orig_mod" in k for k in compiled.state_dict()["target"])


def test_channels_last_weights_train_like_contiguous_ones_and_save_plain_checkpoints(tiny_dataset, tmp_path):
    """Trainer(channels_last=True) (`pretrain --channels-last`, the default on CUDA): the convolution weights of the
    model and its EMA target in channels-last layout, the same losses step for step as the default layout on this
    CPU, and a checkpoint that loads into a model built the usual way."""
    from hclsm.world_model.model import HCLSM

    root, _ = tiny_dataset
    train, val = _splits(root)
    kw = dict(steps=3, val_every=100, ckpt_every=100, progress=False)
    plain = Trainer(CFG, train, val, tmp_path / "plain", **kw)
    assert not any(p.dim() == 4 and not p.is_contiguous() for p in plain.model.parameters())  # CPU default: off
    rows = [plain.train_step() for _ in range(3)]
    cl = Trainer(CFG, train, val, tmp_path / "cl", channels_last=True, **kw)
    convs = [p for m in (cl.model, cl.target) for p in m.parameters() if p.dim() == 4]
    assert all(p.is_contiguous(memory_format=torch.channels_last) for p in convs)
    assert any(not p.is_contiguous() for p in convs)  # (1 x 1 kernels are both layouts at once)
    for a in rows:
        b = cl.train_step()
        assert b["total"] == pytest.approx(a["total"], rel=1e-4), (a, b)
    fresh = HCLSM(CFG, train.normalizer)
    fresh.load_state_dict(cl.state_dict()["model"])
    for (k, p), q in zip(cl.model.state_dict().items(), fresh.state_dict().values(), strict=True):
        assert torch.equal(p, q), k


@pytest.mark.xdist_group("tiny_run")
def test_fit_dynamics_rollout_is_observe_then_imagine(tiny_run, tiny_dataset):
    """The refit's training rollout (posteriors of a window encoded once, then the dynamics) computes what the
    evaluations and planners compute: `observe` on the context, `imagine` under the recorded actions."""
    from hclsm.training import fit_dynamics
    from hclsm.training.checkpoint import load_model

    _, res, _ = tiny_run
    model = load_model(res.run_dir / "model.pt")
    clips = PushTClips.open(tiny_dataset[0])
    win = fit_dynamics.collect(model, clips, starts=3, context=3, horizon=6, seed=0)
    with torch.no_grad():
        z, p = fit_dynamics.rollout(model, win, context=3)
    assert z.shape == (3, 6, CFG.n_slots, CFG.d_slot) and p.shape == (3, 6, CFG.n_slots)
    for i in range(3):
        e, s = win["window"][i].tolist()
        ep = clips.episode(e)
        f = torch.from_numpy(ep["frames"][s:s + 3]).permute(0, 3, 1, 2)[None]
        with torch.no_grad():
            st = model.observe(f, win["actions"][i:i + 1, :2])
            traj = model.imagine(st, win["actions"][i:i + 1, 2:])
        torch.testing.assert_close(z[i], traj.slots[0], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(p[i], traj.alive[0], rtol=1e-4, atol=1e-5)


@pytest.mark.xdist_group("tiny_run")
def test_fit_dynamics_lowers_rollout_errors_and_changes_only_the_dynamics(tiny_run, tiny_dataset, tmp_path, capsys):
    from hclsm.training import fit_dynamics

    _, res, _ = tiny_run
    src, out = res.run_dir / "model.pt", tmp_path / "dyn.pt"
    with pytest.raises(SystemExit, match="must differ"):
        fit_dynamics.main(["--checkpoint", str(src), "--data", str(tiny_dataset[0]), "--out", str(src)])
    with pytest.raises(SystemExit, match="smaller --horizon"):
        fit_dynamics.main(["--checkpoint", str(src), "--data", str(tiny_dataset[0]), "--out", str(out),
                           "--horizon", "500", "--device", "cpu"])
    with pytest.raises(SystemExit, match="--lr must be"):
        fit_dynamics.main(["--checkpoint", str(src), "--data", str(tiny_dataset[0]), "--out", str(out),
                           "--lr", "nan"])
    with pytest.raises(SystemExit, match="--time-budget must be"):
        fit_dynamics.main(["--checkpoint", str(src), "--data", str(tiny_dataset[0]), "--out", str(out),
                           "--time-budget", "0"])
    assert not out.exists()  # nothing written by the refused runs
    args = ["--checkpoint", str(src), "--data", str(tiny_dataset[0]), "--starts", "60", "--horizon", "8", "--lr", "1e-3",
            "--w-features", "0.3", "--cache", str(tmp_path / "windows.pt"), "--device", "cpu"]
    with pytest.raises(SystemExit, match="--encode-only writes the windows to --cache"):
        fit_dynamics.main(["--checkpoint", str(src), "--data", str(tiny_dataset[0]), "--out", str(out), "--encode-only"])
    fit_dynamics.main([*args, "--out", str(out), "--encode-only"])  # the windows alone: no model written
    assert (tmp_path / "windows.pt").exists() and not out.exists()
    fit_dynamics.main([*args, "--out", str(out), "--steps", "150"])
    assert "read the encoded windows" in capsys.readouterr().out
    fit_dynamics.main([*args, "--out", str(tmp_path / "again.pt"), "--steps", "2"])  # the same windows: from the cache
    assert "read the encoded windows" in capsys.readouterr().out
    # the refit model makes the same posteriors (only its dynamics changed), so its refit may reuse them too
    fit_dynamics.main([*args, "--checkpoint", str(out), "--out", str(tmp_path / "twice.pt"), "--steps", "2"])
    assert "read the encoded windows" in capsys.readouterr().out
    fit_dynamics.main([*args, "--horizon", "6", "--out", str(tmp_path / "h6.pt"), "--steps", "2"])  # other windows
    assert "read the encoded windows" not in capsys.readouterr().out
    # a budget far below one step's time: the schedule ends after the 25 steps that measure the pace, plus one
    fit_dynamics.main([*args, "--out", str(tmp_path / "budget.pt"), "--steps", "400", "--time-budget", "1e-6"])
    budget = torch.load(tmp_path / "budget.pt", weights_only=False)["dynamics_fit"]
    assert budget["steps"] == 26 and budget["log"][-1]["step"] == 25 and budget["time_budget_s"] == 1e-6
    a, b = torch.load(src, weights_only=False), torch.load(out, weights_only=False)
    changed = {k.split(".")[0] for k in a["model"] if not torch.equal(a["model"][k], b["model"][k])}
    assert changed == {"dynamics"}
    fit = b["dynamics_fit"]
    log = fit["log"]
    # the training loss of the 8-step rollouts falls (first logged batch against the mean of the last three)
    first = log[0]["slots"] + log[0]["heads"] + 0.3 * log[0]["features"]
    last = np.mean([r["slots"] + r["heads"] + 0.3 * r["features"] for r in log[-3:]])
    assert last < 0.7 * first, log
    assert len(fit["held_out_after"]["slot_err"]) == 8
    assert all(np.isfinite(v).all() for v in fit["held_out_after"].values())


def _frame_pose_error(model, batch) -> float:
    """frame_pose_loss of a model's posteriors of one batch (all slots, all frames)."""
    from hclsm.world_model.losses import frame_pose_loss, pose_target

    model.eval()
    with torch.no_grad():
        enc = model.encode_sequence(model._frames(batch["frames"]), batch["actions"].float()[:, :-1], need_state=False)
        return frame_pose_loss(model.decoder, enc["slots"].flatten(0, 1),
                               pose_target(batch["env_state"]).flatten(0, 1)).item()


def test_pretraining_teaches_the_slots_frames_the_blocks_pose_only_with_w_frame_pose(tiny_dataset, tmp_path):
    """w_frame_pose pulls every slot's frame towards the block's recorded pose while pretraining (slots and decoder
    together), measured on one fixed training batch: without the term the frames drift, with it they close in."""
    train, val = _splits(tiny_dataset[0])
    with pytest.raises(ValueError, match="w_frame_pose=1.0.*dec_slot_frames=True"):
        CFG.replace(w_frame_pose=1.0)
    with pytest.raises(ValueError, match="w_frame_pose=-0.5.*>= 0"):
        CFG.replace(dec_slot_frames=True, w_frame_pose=-0.5)
    after = {}
    for w in (0.0, 1.0):
        torch.manual_seed(0)
        cfg = CFG.replace(dec_slot_frames=True, w_frame_pose=w, warmup=2, batch_size=4)
        tr = Trainer(cfg, train, val, tmp_path / f"w{w}", steps=8, progress=False, val_every=1000, ckpt_every=1000)
        batch = tr._batch(tr.train_set, np.random.default_rng(0))
        before = _frame_pose_error(tr.model, batch)
        tr.fit()
        after[w] = _frame_pose_error(tr.model, batch)
        logged = [r for r in tr.train_log if "frame_pose" in r]
        assert len(logged) == (len(tr.train_log) if w else 0)
    # 1.26 -> 0.32 with the term and -> 1.47 without (8 steps of 4 clips, this CPU, 2026-12-25)
    assert after[1.0] < 0.5 * before and after[1.0] < 0.5 * after[0.0], (before, after)
