"""The fast frame decoder (slots -> the dream env's pixels): shapes, slot-order invariance, learning on tiny data,
its file and the fingerprint that ties it to one world model, its use in HCLSM-Dream-PushT."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import hclsm  # noqa: F401  (registers HCLSM-Dream-PushT)
from hclsm.envs.dream import pixel_renderer
from hclsm.training.checkpoint import CheckpointError, load_model, model_fingerprint, slot_space_fingerprint
from hclsm.training.fit_frame_decoder import LAYOUTS, decoder_errors, example_loss, main, slot_sets
from hclsm.training.minibatch_fit import fit_minibatches
from hclsm.world_model.frame_decoder import (
    FrameDecoder,
    FrameDecoderConfig,
    load_frame_decoder,
    save_frame_decoder,
)


def small_decoder(d_slot: int = 32, layout: str = "lite") -> FrameDecoder:
    return FrameDecoder(FrameDecoderConfig(d_slot=d_slot, slot_channels=16, channels=8, **LAYOUTS[layout]))


@pytest.mark.parametrize("layout", ["lite", "v1", "patch"])
def test_frame_decoder_shapes_slot_order_and_dead_slots(layout):
    torch.manual_seed(0)
    dec = small_decoder(layout=layout).eval()
    slots, alive = torch.randn(2, 5, 32), torch.ones(2, 5)
    with torch.no_grad():
        img = dec(slots, alive)
        assert img.shape == (2, 3, 96, 96)
        perm = torch.tensor([3, 0, 4, 1, 2])
        torch.testing.assert_close(dec(slots[:, perm], alive[:, perm]), img, atol=1e-5, rtol=0)
        # a dead slot's contents do not matter (its alpha carries log 1e-4, as in the broadcast decoder)
        alive[:, 2] = 0.0
        other = slots.clone()
        other[:, 2] = torch.randn(2, 32) * 5
        a, b = dec(slots, alive), dec(other, alive)
        assert (a - b).abs().max() < 0.05 * (a - dec(slots, torch.ones(2, 5))).abs().max() + 1e-3
    with pytest.raises(ValueError, match=r"\(B, N, 32\)"):
        dec(torch.randn(2, 5, 16), torch.ones(2, 5))
    with pytest.raises(ValueError, match="alive"):
        dec(slots, torch.ones(2, 4))
    with pytest.raises(ValueError, match="slot_kernel must be 1 or 3, got 5"):
        FrameDecoder(FrameDecoderConfig(slot_kernel=5))
    with pytest.raises(ValueError, match="subpixel_scale must be 2, or 4 with subpixel_out=True; got 4"):
        FrameDecoder(FrameDecoderConfig(subpixel_scale=4))
    if layout == "patch":  # no 48 x 48 stage: two upsamplings by layers, the last x4 by the pixel shuffle
        assert sum(isinstance(m, torch.nn.ConvTranspose2d) for m in dec.up) == 1
        assert dec.up[-1].upscale_factor == 4 and dec.up[-2].out_channels == 48


def test_a_file_saved_before_the_lite_layout_loads_as_the_v1_layout(tmp_path):
    """Session 22's file has no slot_kernel / subpixel_out in its config: it must load as the layout it was
    trained in (3x3 per-slot convolution, transposed last layer) with its weights, not as the lite one."""
    torch.manual_seed(0)
    v1 = small_decoder(layout="v1").eval()
    save_frame_decoder(v1, tmp_path / "v1.pt", {"teacher_fingerprint": "x"})
    blob = torch.load(tmp_path / "v1.pt", weights_only=False)
    for k in ("slot_kernel", "subpixel_out", "subpixel_scale"):
        del blob["config"][k]
    torch.save(blob, tmp_path / "v1.pt")
    back = load_frame_decoder(tmp_path / "v1.pt")
    assert back.per_slot[1].kernel_size == (3, 3) and isinstance(back.up[-1], torch.nn.ConvTranspose2d)
    slots, alive = torch.randn(1, 5, 32), torch.ones(1, 5)
    with torch.no_grad():  # the file stores fp16 weights
        torch.testing.assert_close(back(slots, alive), v1.half().float()(slots, alive), atol=1e-4, rtol=0)


def test_a_lite_file_saved_before_the_patch_layout_loads_as_the_lite_layout(tmp_path):
    """Session 25's shipped file has no subpixel_scale: it is the lite layout (x2 from 48 x 48), weights and all."""
    torch.manual_seed(0)
    lite = small_decoder(layout="lite").eval()
    save_frame_decoder(lite, tmp_path / "lite.pt", {"teacher_fingerprint": "x"})
    blob = torch.load(tmp_path / "lite.pt", weights_only=False)
    del blob["config"]["subpixel_scale"]
    torch.save(blob, tmp_path / "lite.pt")
    back = load_frame_decoder(tmp_path / "lite.pt")
    assert back.cfg.subpixel_scale == 2 and back.up[-1].upscale_factor == 2
    slots, alive = torch.randn(1, 5, 32), torch.ones(1, 5)
    with torch.no_grad():  # the file stores fp16 weights: equal within their rounding
        torch.testing.assert_close(back(slots, alive), lite.half().float()(slots, alive), atol=1e-3, rtol=0)


def test_model_fingerprint_names_the_weights(dream_checkpoint):
    a, b = load_model(dream_checkpoint), load_model(dream_checkpoint)
    assert model_fingerprint(a) == model_fingerprint(b)
    with torch.no_grad():
        next(b.parameters()).add_(1e-3)
    assert model_fingerprint(a) != model_fingerprint(b)


def test_a_frame_decoder_survives_a_dynamics_refit_but_not_a_new_decoder(dream_checkpoint, tmp_path):
    """The frame decoder imitates how a model makes and draws its slots (perception, slot attention, decoder): a model
    whose dynamics or heads were refit (fit_dynamics, fit_heads) keeps it; one whose decoder changed is refused."""
    from hclsm.envs.dream import pixel_renderer

    model = load_model(dream_checkpoint)
    f = tmp_path / "fd.pt"
    save_frame_decoder(small_decoder(model.cfg.d_slot).eval(), f, {"teacher_fingerprint": slot_space_fingerprint(model)})
    full = model_fingerprint(model)
    with torch.no_grad():
        next(model.dynamics.parameters()).add_(1e-3)
        next(model.pose_head.parameters()).add_(1e-3)
    assert model_fingerprint(model) != full
    assert pixel_renderer(model, "frame", f)[1] == "frame"
    with torch.no_grad():
        next(model.decoder.parameters()).add_(1e-3)
    with pytest.raises(ValueError, match="distilled from another world model"):
        pixel_renderer(model, "frame", f)
    assert pixel_renderer(model, "auto")[1] == "slots"  # the shipped file is not this model's: the broadcast decoder


@pytest.mark.xdist_group("tiny_run")
def test_frame_decoder_learns_the_tiny_models_images(tiny_run, tiny_dataset):
    """200 steps on 4 tiny episodes' slot sets: on the 2 held-out episodes' the error against the broadcast
    decoder's images falls below 5% of the untrained decoder's, and against the real frames it is within 20% of
    the broadcast decoder's own (measured 2026-12-19: 0.0042 from 0.196; 0.0223 against 0.0236). The tiny model's
    images barely vary after its 45 training steps (their mean image is 0.0008 off), so the test does not ask
    for more than the mean."""
    from hclsm.data.clips import PushTClips

    _, res, _ = tiny_run
    model = load_model(res.run_dir / "model.pt")
    train_clips, val_clips = PushTClips.open(tiny_dataset[0]).split(0.34, seed=0)
    train = slot_sets(model, train_clips, horizon=10, start_every=10)
    val = slot_sets(model, val_clips, horizon=10, start_every=10)
    assert len(train["real"]) == sum(train_clips.ep_len[e] for e in train_clips.episodes)
    assert len(train["slots"]) > len(train["real"])  # the imagined slot sets follow the posterior ones
    background = train_clips.median_frame().float() / 255.0
    torch.manual_seed(0)
    dec = small_decoder(model.cfg.d_slot)
    before = decoder_errors(dec, val, background)["mse"]
    fit_minibatches(dec, len(train["slots"]), 32, lambda i: example_loss(dec, train, i, background, 10.0),
                    steps=200, lr=3e-3)
    after = decoder_errors(dec, val, background)
    assert after["mse"] < 0.05 * before, (after, before)
    assert after["real_mse_fast"] < 1.2 * after["real_mse_broadcast"], after


def test_fit_cli_writes_a_file_the_env_uses_and_refuses_bad_input(tiny_dataset, tmp_path, dream_checkpoint):
    out = tmp_path / "fd.pt"
    argv = ["--checkpoint", str(dream_checkpoint), "--data", str(tiny_dataset[0]), "--out", str(out),
            "--horizon", "10", "--start-every", "15"]
    record = main(argv + ["--steps", "3", "--eval-every", "2"])
    assert out.exists() and out.with_suffix(".png").exists() and (tmp_path / "fd_examples.png").exists()
    fd = load_frame_decoder(out)
    model = load_model(dream_checkpoint)
    assert fd.fit_record["teacher_fingerprint"] == slot_space_fingerprint(model) == record["teacher_fingerprint"]
    assert [h["step"] for h in record["history"]] == [0, 2, 3]
    # the env draws with it when asked, and its spaces and checks hold
    env = gym.make("HCLSM-Dream-PushT", checkpoint=dream_checkpoint, device="cpu", pixel_decoder="frame",
                   frame_decoder=out).unwrapped
    assert env.core.pixel_decoder == "frame"
    from gymnasium.utils.env_checker import check_env

    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    with torch.no_grad():
        expected = fd(env.core.state.slots, env.core.state.alive).clamp(0, 1)
    np.testing.assert_array_equal(obs["pixels"], (expected[0] * 255).round().byte().permute(1, 2, 0).numpy())
    assert env.render().shape == (96, 96, 3)
    # bad input: nothing written
    for bad, match in ((["--steps", "0"], "--steps 0"), (["--horizon", "0"], "--horizon 0")):
        with pytest.raises(SystemExit, match=match):
            main(argv[:-4] + ["--out", str(tmp_path / "bad.pt")] + bad)
    with pytest.raises(SystemExit, match="does not exist"):
        main(["--checkpoint", str(tmp_path / "missing.pt"), "--data", str(tiny_dataset[0]),
              "--out", str(tmp_path / "bad.pt")])
    assert not (tmp_path / "bad.pt").exists()
    with pytest.raises(CheckpointError, match="not a frame decoder"):
        load_frame_decoder(dream_checkpoint)


def test_dream_env_picks_its_pixel_decoder(dream_checkpoint, tmp_path):
    model = load_model(dream_checkpoint)
    # the shipped frame decoder belongs to the shipped model: "auto" falls back to the broadcast decoder ...
    render, name = pixel_renderer(model, "auto")
    assert name == "slots"
    # ... and "frame" refuses it, naming the fix
    with pytest.raises(ValueError, match="fit_frame_decoder"):
        pixel_renderer(model, "frame")
    with pytest.raises(ValueError, match="pixel_decoder must be one of"):
        pixel_renderer(model, "fast")
    with pytest.raises(CheckpointError, match="does not exist"):
        pixel_renderer(model, "auto", tmp_path / "none.pt")
    env = gym.make("HCLSM-Dream-PushT", checkpoint=dream_checkpoint, device="cpu").unwrapped
    obs, _ = env.reset(seed=0)
    with torch.no_grad():
        expected = model.render(env.core.state).clamp(0, 1)
    np.testing.assert_array_equal(obs["pixels"], (expected[0] * 255).round().byte().permute(1, 2, 0).numpy())


def test_shipped_frame_decoder_matches_the_shipped_models_images():
    """The shipped pair: the default env draws with the frame decoder, and over a 30-step dream from gym_pusht's
    reset its images stay within the error the fit record reports against the broadcast decoder (x3)."""
    env = gym.make("HCLSM-Dream-PushT", device="cpu").unwrapped
    assert env.core.pixel_decoder == "frame"
    model, fd = env.core.model, load_frame_decoder()
    env.reset(seed=5)
    rng = np.random.default_rng(0)
    errs = []
    with torch.no_grad():
        for _ in range(30):
            env.step(rng.uniform(50, 450, 2).astype(np.float32))
            st = env.core.state
            a = (model.render(st).clamp(0, 1) * 255).round() / 255
            b = (fd(st.slots, st.alive).clamp(0, 1) * 255).round() / 255
            errs.append(((a - b) ** 2).mean().item())
    assert np.mean(errs) < 3 * fd.fit_record["held_out"]["mse"], (np.mean(errs), fd.fit_record["held_out"])


def test_frame_decoder_speed_times_each_file_and_refuses_a_missing_one(tmp_path):
    """benchmarks/frame_decoder_speed.py: one median per file and kind, bf16 images compared with fp32 ones on the same
    slots (a decoder whose images are far apart in bf16 would show it), bad input named."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from frame_decoder_speed import main as speed

    torch.manual_seed(0)
    f = tmp_path / "fd.pt"
    save_frame_decoder(small_decoder(128).eval(), f, {"teacher_fingerprint": "x"})
    res = speed(["--files", str(f), "--bf16", "--no-compile", "--rounds", "2", "--calls", "2", "--out", str(tmp_path)])
    assert set(res["median_ms"]) == {f"{f} fp32", f"{f} bf16"} and all(v > 0 for v in res["median_ms"].values())
    assert all(len(v) == 2 for v in res["rounds_ms"].values())
    assert 0 <= res["bf16_max_uint8_diff"][str(f)] <= 8, res["bf16_max_uint8_diff"]
    assert (tmp_path / "frame_decoder_speed_cpu_eager.md").exists()
    with pytest.raises(SystemExit):
        speed(["--files", str(tmp_path / "none.pt")])
    with pytest.raises(SystemExit):
        speed(["--files", str(f), "--rounds", "0"])
