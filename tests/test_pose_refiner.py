"""The pose refiner (frame + guessed block pose -> a better pose): its view, its update, learning, its file."""

import numpy as np
import pytest
import torch

from hclsm.data.clips import PushTClips
from hclsm.envs.pusht_sim import BLOCK, object_masks
from hclsm.geometry import wrap_angle
from hclsm.training.checkpoint import CheckpointError
from hclsm.training.fit_pose_refiner import fit, frames_and_poses, main, perturbed, refined_errors
from hclsm.world_model.pose_refiner import (
    PoseRefiner,
    PoseRefinerConfig,
    RefinedReader,
    correction_target,
    load_pose_refiner,
    save_pose_refiner,
)


def _block_frame(pose) -> torch.Tensor:
    """(1, 3, 96, 96) float: the T drawn white on black at `pose`, the agent far off in a corner."""
    state = np.array([*pose, 0, 0, 0, 5.0, 5.0, 0, 0])
    m = torch.from_numpy(object_masks(state, goal_pose=np.array([-500.0, -500.0, 0.0])) == BLOCK).float()
    return m[None, None].expand(1, 3, 96, 96).contiguous()


def test_the_view_shows_the_tee_the_same_wherever_it_lies_and_only_at_its_pose():
    """Two poses far apart (position and angle): the views at the true poses agree up to resampling; a view 12 px
    off does not."""
    r = PoseRefiner(PoseRefinerConfig(view=48))
    a, b = torch.tensor([[200.0, 300.0, 0.3]]), torch.tensor([[330.0, 180.0, 2.2]])
    va, vb = r.view(_block_frame(a[0]), a), r.view(_block_frame(b[0]), b)
    off = r.view(_block_frame(b[0]), b + torch.tensor([[12.0, 0.0, 0.0]]))
    assert va.mean() > 0.2  # the T fills a good part of the view
    assert (va - vb).abs().mean() < 0.06 < (va - off).abs().mean(), ((va - vb).abs().mean(), (va - off).abs().mean())


def test_a_step_with_the_exact_correction_lands_on_the_true_pose(monkeypatch):
    r = PoseRefiner()
    guess = torch.tensor([[250.0, 260.0, 3.0], [100.0, 400.0, -1.0]])
    true = torch.tensor([[256.0, 251.0, -3.1], [90.0, 405.0, -0.8]])  # the first wraps across pi
    monkeypatch.setattr(r, "forward", lambda frames, g: correction_target(g, true))
    out = r.step(torch.zeros(2, 3, 96, 96), guess)
    torch.testing.assert_close(out[:, :2], true[:, :2])
    assert wrap_angle(out[:, 2] - true[:, 2]).abs().max() < 1e-5
    # an untrained refiner keeps the guess (its last layer starts at zero)
    torch.testing.assert_close(PoseRefiner().refine(torch.zeros(2, 3, 96, 96), guess), guess)


def test_bad_frames_and_guesses_are_refused():
    r = PoseRefiner()
    with pytest.raises(ValueError, match="channels last"):
        r.view(torch.zeros(1, 96, 96, 3), torch.zeros(1, 3))
    with pytest.raises(ValueError, match=r"guess must be \(2, 3\)"):
        r.view(torch.zeros(2, 3, 96, 96), torch.zeros(2, 4))


def test_the_refiner_learns_to_correct_guesses_on_tiny_data(tiny_dataset):
    """200 steps on 4 episodes (about 20 s on a CPU): on the 2 held-out ones, guesses 8 px / 8 deg off per axis
    come back to under a quarter of their position error and a third of their angle error in 3 steps (measured
    2026-12-15: 10.4 -> 0.86 px, 6.3 -> 0.17 deg)."""
    train, val = PushTClips.open(tiny_dataset[0]).split(0.34, seed=0)
    x, y = frames_and_poses(train)
    xv, yv = frames_and_poses(val)
    torch.manual_seed(0)
    r = PoseRefiner(PoseRefinerConfig(width=16, hidden=64))
    fit(r, x, y, steps=200, batch=32, lr=2e-3, noise_px=(2.0, 12.0), noise_deg=(2.0, 12.0))
    guesses = perturbed(yv, (8.0, 8.0), (8.0, 8.0), torch.Generator().manual_seed(5))
    err = refined_errors(r, xv, yv, guesses)
    assert err["block_px_3"] < 0.25 * err["block_px_0"], err
    assert err["angle_deg_3"] < 0.33 * err["angle_deg_0"], err


def test_fit_cli_writes_a_file_that_loads_and_refuses_bad_input(tiny_dataset, tmp_path):
    out = tmp_path / "pr.pt"
    record = main(["--data", str(tiny_dataset[0]), "--out", str(out), "--steps", "3", "--eval-every", "2"])
    assert out.exists() and out.with_suffix(".png").exists()
    assert [h["step"] for h in record["history"]] == [0, 2, 3] and record["reader"] == "shipped"
    r = load_pose_refiner(out)
    assert r.fit_record["held_out"] == record["held_out"]
    with pytest.raises(SystemExit):  # argparse: names the value and the form
        main(["--data", str(tiny_dataset[0]), "--out", str(tmp_path / "x.pt"), "--noise-px", "5,1"])
    with pytest.raises(SystemExit, match="--batch 0: must be >= 1"):
        main(["--data", str(tiny_dataset[0]), "--out", str(tmp_path / "x.pt"), "--batch", "0"])
    with pytest.raises(SystemExit, match="does not exist"):
        main(["--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x.pt")])
    assert not (tmp_path / "x.pt").exists()  # nothing half-written


def test_pose_refiner_files_are_checked_and_refine_the_readers_pose(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist; fit one"):
        load_pose_refiner(tmp_path / "missing.pt")
    torch.manual_seed(0)
    good = tmp_path / "good.pt"
    model = PoseRefiner(PoseRefinerConfig(width=8, hidden=16))
    torch.nn.init.normal_(model.head[-1].weight, std=0.1)  # a refiner that moves the guess
    save_pose_refiner(model, good, {"steps": 0})
    (tmp_path / "cut.pt").write_bytes(good.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="truncated"):
        load_pose_refiner(tmp_path / "cut.pt")
    torch.save({"format": "hclsm-state-reader-v1"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a pose refiner"):
        load_pose_refiner(tmp_path / "other.pt")

    class Reader:
        def read(self, frames):
            return torch.tensor([[10.0, 20.0]]), torch.tensor([[200.0, 250.0, 0.5]])

    refiner = load_pose_refiner(good)
    frames = torch.rand(1, 3, 96, 96)
    agent, pose = RefinedReader(Reader(), refiner, iterations=2).read(frames)
    torch.testing.assert_close(agent, torch.tensor([[10.0, 20.0]]))
    expected = refiner.step(frames, refiner.step(frames, torch.tensor([[200.0, 250.0, 0.5]])))
    torch.testing.assert_close(pose, expected)
    assert (pose - torch.tensor([[200.0, 250.0, 0.5]])).abs().max() > 1e-3


def test_plan_pusht_refines_the_readers_pose_by_default_and_needs_the_reader_for_it(dream_checkpoint, tmp_path, capsys):
    from agents import plan_pusht

    pr = tmp_path / "pr.pt"
    save_pose_refiner(PoseRefiner(PoseRefinerConfig(width=8, hidden=16)), pr, {})

    def agent(*extra):
        args = plan_pusht.make_parser().parse_args(["--checkpoint", str(dream_checkpoint), "--device", "cpu", *extra])
        return plan_pusht.build_agent(args, torch.device("cpu"))[0]

    with pytest.raises(SystemExit, match="--pose-refiner refines the reader's reading of the block; it needs --reader"):
        agent("--reader", "none", "--pose-refiner", str(pr))
    with pytest.raises(SystemExit, match="does not exist"):
        agent("--pose-refiner", str(tmp_path / "nope.pt"))
    assert agent("--pose-refiner", str(pr)).reader.refiner.cfg.width == 8
    assert isinstance(agent().reader, RefinedReader)  # the shipped file, on by default
    assert agent().reader.turns == plan_pusht.POSE_TURNS and agent("--pose-turns", "4").reader.turns == 4
    with pytest.raises(SystemExit):
        plan_pusht.make_parser().parse_args(["--pose-turns", "0"])
    assert not isinstance(agent("--pose-refiner", "none").reader, RefinedReader)
    assert agent("--reader", "none").reader is None  # the default switches itself off, with a note
    assert "pose refiner off: it needs the state reader" in capsys.readouterr().err


def test_turning_about_the_centroid_keeps_the_centroid_where_shapely_puts_it():
    import shapely.geometry as sg

    from hclsm.geometry import TEE_CENTROID, from_block_frame, tee_polygons, turned_about_centroid

    pose = torch.tensor([[200.0, 300.0, 0.4]], dtype=torch.float64)
    union = sg.Polygon(tee_polygons(pose[0].numpy())[0]).union(sg.Polygon(tee_polygons(pose[0].numpy())[1]))
    centre = from_block_frame(pose, torch.tensor([TEE_CENTROID], dtype=torch.float64))[0, 0]
    np.testing.assert_allclose(centre.numpy(), np.array(union.centroid.coords[0]), atol=1e-6)
    for angle in (0.7, -2.0, np.pi / 2):
        q = turned_about_centroid(pose, angle)
        torch.testing.assert_close(from_block_frame(q, torch.tensor([TEE_CENTROID], dtype=torch.float64))[0, 0], centre)
        assert abs(float(q[0, 2] - pose[0, 2]) - angle) < 1e-9
    torch.testing.assert_close(turned_about_centroid(pose, 2 * np.pi)[:, :2], pose[:, :2])


def test_refining_from_four_turns_recovers_a_quarter_turn_misreading_in_a_corner():
    """P1 held-out pair 41's goal: the T in the top-right corner, which the state reader reads a quarter turn off.
    From that guess the shipped refiner alone stays over 20 deg off; with turns=4 it lands within 3 px and 2 deg
    (measured 2026-12-20: 0.9 px, 0.2 deg from the reader's own reading). Bad turns are refused."""
    from hclsm.envs import pusht_sim
    from hclsm.geometry import turned_about_centroid

    goal = np.array([534.15, 21.05, 1.5694, 0, 0, 0, 492.79, 32.38, 0, 0])
    env = pusht_sim.make_env()
    env.reset(seed=0)
    frame = torch.from_numpy(pusht_sim.render_goal_image(env, goal)).permute(2, 0, 1)[None]
    true = torch.tensor(goal[None, :3], dtype=torch.float32)

    class QuarterOff:  # the reader's misreading: the right T, turned a quarter about its centroid, a little off
        def read(self, frames):
            return torch.zeros(1, 2), turned_about_centroid(true, np.pi / 2) + torch.tensor([[4.0, -3.0, 0.05]])

    refiner = load_pose_refiner()

    def off(pose):
        return float((pose[0, :2] - true[0, :2]).norm()), float(wrap_angle(pose[0, 2] - true[0, 2]).abs().rad2deg())

    assert off(RefinedReader(QuarterOff(), refiner).read(frame)[1])[1] > 20
    px, deg = off(RefinedReader(QuarterOff(), refiner, turns=4).read(frame)[1])
    assert px < 3 and deg < 2, (px, deg)
    with pytest.raises(ValueError, match="turns must be >= 1"):
        RefinedReader(QuarterOff(), refiner, turns=0)


def test_pose_reading_turns_reads_every_nth_frame_both_ways(tiny_dataset, tmp_path):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from pose_reading_turns import main as turns

    clips = PushTClips.open(tiny_dataset[0])
    res = turns(["--data", str(tiny_dataset[0]), "--every", "10", "--out", str(tmp_path)])
    assert res["frames"] == sum(-(-int(clips.ep_len[e]) // 10) for e in clips.episodes)
    for k in ("turns 1", "turns 4"):  # the shipped reader and refiner read the tiny data's T to a few px
        assert res[k]["px_median"] < 5 and 0 <= res[k]["over_20_deg"] <= res["frames"], res[k]
    assert all(b["px"][0] != b["px"][1] or b["deg"][0] != b["deg"][1] for b in res["better"] + res["worse"])
    with pytest.raises(SystemExit):
        turns(["--data", str(tiny_dataset[0]), "--turns", "1"])
