"""The state reader (frame -> agent position, block pose): shapes, learning on tiny data, its file, its use in P1."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from hclsm.data.clips import PushTClips
from hclsm.training.checkpoint import CheckpointError
from hclsm.training.fit_reader import fit, frames_and_targets, main, reader_errors
from hclsm.world_model.state_reader import (
    StateReader,
    StateReaderConfig,
    load_reader,
    reader_targets,
    save_reader,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def test_reader_reads_px_and_radians_and_refuses_channels_last():
    torch.manual_seed(0)
    r = StateReader(StateReaderConfig(width=8, keypoints=4, hidden=16)).eval()
    frames = torch.randint(0, 256, (3, 3, 96, 96), dtype=torch.uint8)
    out = r(frames)
    assert out.shape == (3, 6)
    agent, pose = r.read(frames)
    assert agent.shape == (3, 2) and pose.shape == (3, 3)
    torch.testing.assert_close(agent, (out[:, :2] + 1) * 256)
    torch.testing.assert_close(pose[:, 2], torch.atan2(out[:, 5], out[:, 4]))
    # uint8 and [0, 1] floats are the same frames
    torch.testing.assert_close(r(frames.float() / 255), out)
    with pytest.raises(ValueError, match="channels last"):
        r(frames.permute(0, 2, 3, 1))
    # targets: px -> px / 256 - 1, angle -> cos, sin
    t = reader_targets(torch.tensor([[256.0, 0.0]]), torch.tensor([[512.0, 256.0, np.pi / 2]]))
    torch.testing.assert_close(t, torch.tensor([[0.0, -1.0, 1.0, 0.0, 0.0, 1.0]]), atol=1e-6, rtol=0)


def test_reader_learns_the_block_position_on_tiny_data(tiny_dataset):
    """300 steps (about a minute on a CPU core) on 4 episodes: on the 2 held-out ones the block position
    error falls below 0.6x that of predicting the training mean (measured 2026-12-15: 80 vs 204 px)."""
    train, val = PushTClips.open(tiny_dataset[0]).split(0.34, seed=0)
    x, y = frames_and_targets(train)
    xv, yv = frames_and_targets(val)
    mean_block = ((y[:, 2:4].mean(0) - yv[:, 2:4]) * 256).norm(dim=-1).mean().item()
    torch.manual_seed(0)
    reader = StateReader(StateReaderConfig(width=16, keypoints=8, hidden=128))
    before = reader_errors(reader, xv, yv)["block_px"]
    fit(reader, x, y, steps=300, batch=32)
    after = reader_errors(reader, xv, yv)
    assert after["block_px"] < 0.6 * mean_block < before, (after, mean_block, before)


def test_fit_reader_cli_writes_a_loadable_file_and_refuses_bad_input(tiny_dataset, tmp_path, dream_checkpoint):
    out = tmp_path / "reader.pt"
    record = main(["--data", str(tiny_dataset[0]), "--out", str(out), "--steps", "3", "--eval-every", "2"])
    assert out.exists() and out.with_suffix(".png").exists()
    assert [h["step"] for h in record["history"]] == [0, 2, 3] and record["train_frames"] > record["val_frames"] > 0
    r = load_reader(out)
    assert r.fit_record["held_out"] == record["held_out"]
    f = torch.zeros(1, 3, 96, 96)
    assert torch.isfinite(r(f)).all()
    with pytest.raises(SystemExit, match="--steps 0: must be >= 1"):
        main(["--data", str(tiny_dataset[0]), "--out", str(tmp_path / "x.pt"), "--steps", "0"])
    assert not (tmp_path / "x.pt").exists()
    # --init fine-tunes a reader file: it starts where that one ended (its held-out errors at step 0) and keeps its
    # record; a file that is no reader is refused with nothing written
    tuned = main(["--init", str(out), "--data", str(tiny_dataset[0]), "--out", str(tmp_path / "tuned.pt"),
                  "--steps", "2", "--eval-every", "2"])
    assert tuned["history"][0]["block_px"] == pytest.approx(record["held_out"]["block_px"], rel=1e-5)
    assert tuned["previous"]["held_out"] == record["held_out"] and tuned["init"] == str(out)
    with pytest.raises(SystemExit, match=r"--init .*tiny\.pt.*is not a state reader"):
        main(["--init", str(dream_checkpoint), "--data", str(tiny_dataset[0]), "--out", str(tmp_path / "y.pt")])
    assert not (tmp_path / "y.pt").exists()
    with pytest.raises(CheckpointError, match="is not a state reader"):
        load_reader(dream_checkpoint)  # an HCLSM checkpoint
    (tmp_path / "cut.pt").write_bytes(out.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="truncated"):
        load_reader(tmp_path / "cut.pt")
    with pytest.raises(CheckpointError, match="fit_reader"):
        load_reader(tmp_path / "missing.pt")


def test_p1_agent_reads_the_goal_with_the_reader_and_shifts_poses_by_the_heads_error(dream_checkpoint, tmp_path):
    from agents.plan_pusht import ModelAgent
    from hclsm.planners import CEM, PlannerConfig
    from hclsm.planners.costs import pose_distance, pose_to_world
    from hclsm.training.checkpoint import load_model

    torch.manual_seed(1)
    save_reader(StateReader(StateReaderConfig(width=8, keypoints=4, hidden=16)), tmp_path / "r.pt", {})
    reader = load_reader(tmp_path / "r.pt")
    model = load_model(dream_checkpoint)
    goal = np.full((96, 96, 3), 255, np.uint8)
    goal[40:60, 30:50] = (120, 130, 150)
    frame = np.full((96, 96, 3), 255, np.uint8)
    frame[10:30, 60:80] = (120, 130, 150)
    agent = ModelAgent(model, CEM(PlannerConfig(samples=8, iterations=1, elites=2, horizon=2)), "p1",
                       torch.device("cpu"), reader=reader)
    agent.reset(goal_image=goal)
    agent.act({"pixels": frame, "agent_pos": np.array([100.0, 200.0], np.float32)}, None)
    cost = agent._make_cost(agent.mpc.last_state)
    g_agent, g_pose = reader.read(torch.from_numpy(goal).permute(2, 0, 1)[None])
    torch.testing.assert_close(cost.goal_agent, model.normalizer.normalize(g_agent[0].double()).float())
    torch.testing.assert_close(cost.goal_pose, g_pose[0])
    with torch.no_grad():
        head_now = pose_to_world(model.block_pose(agent.mpc.last_state)[0])
    _, now = reader.read(torch.from_numpy(frame).permute(2, 0, 1)[None])
    torch.testing.assert_close(cost.pose_offset, now[0] - head_now)
    # the pose term is costed at the head's imagined pose moved by that offset
    traj = model.imagine(agent.mpc.last_state, torch.zeros(1, 1, 2))
    plain = ModelAgent(model, CEM(PlannerConfig(samples=8, iterations=1, elites=2, horizon=2)), "p1",
                       torch.device("cpu"), reader=reader)
    plain.goal_cost_args, plain.mpc.observed_agent_pos = agent.goal_cost_args, agent.mpc.observed_agent_pos
    no_offset = plain._make_cost(agent.mpc.last_state)  # no frames seen: no pose offset
    assert no_offset.pose_offset is None
    with torch.no_grad():
        imagined = pose_to_world(model.block_pose(traj)[:, -1])
        expected = cost.w_pose * (pose_distance(imagined + cost.pose_offset, cost.goal_pose)
                                  - pose_distance(imagined, cost.goal_pose))
        torch.testing.assert_close(cost(traj) - no_offset(traj), expected, rtol=1e-4, atol=1e-5)


def test_p2_cost_shifts_imagined_agent_and_block_by_the_heads_errors_on_the_present(dream_checkpoint, tmp_path):
    from agents.plan_pusht import ModelAgent
    from hclsm.planners import CEM, PlannerConfig
    from hclsm.planners.costs import SUCCESS_COVERAGE, TaskCost, p2_cost, pose_distance, pose_to_world
    from hclsm.training.checkpoint import load_model

    torch.manual_seed(2)
    save_reader(StateReader(StateReaderConfig(width=8, keypoints=4, hidden=16)), tmp_path / "r.pt", {})
    reader, model = load_reader(tmp_path / "r.pt"), load_model(dream_checkpoint)
    frame = np.full((96, 96, 3), 255, np.uint8)
    frame[10:30, 60:80] = (120, 130, 150)
    agent = ModelAgent(model, CEM(PlannerConfig(samples=8, iterations=1, elites=2, horizon=2)), "p2",
                       torch.device("cpu"), reader=reader)
    agent.reset()
    agent.act({"pixels": frame, "agent_pos": np.array([300.0, 120.0], np.float32)}, None)
    state = agent.mpc.last_state
    cost = agent._make_cost(state)
    assert isinstance(cost, TaskCost)
    with torch.no_grad():
        head_agent, head_pose = model.agent_position(state)[0], pose_to_world(model.block_pose(state)[0])
    observed = model.normalizer.normalize(torch.tensor([300.0, 120.0], dtype=torch.float64)).float()
    torch.testing.assert_close(cost.agent_offset, observed - head_agent)
    torch.testing.assert_close(cost.pose_offset, reader.read(torch.from_numpy(frame).permute(2, 0, 1)[None])[1][0]
                               - head_pose)
    # a present-state "trajectory" is costed where the observation and the reader put it: the approach term is
    # the observed agent's distance to the reader's block
    traj = model.imagine(state, torch.zeros(1, 1, 2))
    bare = TaskCost(model)
    with torch.no_grad():
        pose = pose_to_world(model.block_pose(traj)) + cost.pose_offset
        agent_px = model.normalizer.unnormalize(model.agent_position(traj)[:, -1] + cost.agent_offset)
        expected_approach = (agent_px - pose[:, -1, :2]).norm(dim=-1) / 256.0
        cov = SUCCESS_COVERAGE * model.reward(traj)
        expected = p2_cost(pose_distance(pose, bare.goal_pose), cov) + bare.w_approach * expected_approach
        torch.testing.assert_close(cost(traj), expected)


def test_view_gated_reader_takes_the_off_table_readers_pose_only_where_it_reads_the_tee_partly_out(
        dream_checkpoint, tmp_path):
    """ViewGatedReader: frames read as the main reader, but where the off-table reader reads less than 97% of the T
    in view, whose block pose it takes (the agent stays the main reader's); plan_pusht --off-table-reader puts it in
    front of the pose refiner and needs the state reader."""
    from agents import plan_pusht
    from hclsm.world_model.pose_refiner import RefinedReader
    from hclsm.world_model.state_reader import ViewGatedReader

    class Fixed:  # a reader that reads the same for any frames
        def __init__(self, agent, pose):
            self.agent, self.pose = torch.tensor(agent), torch.tensor(pose)

        def read(self, frames):
            return self.agent, self.pose

    main_r = Fixed([[1.0, 2.0], [3.0, 4.0]], [[256.0, 256.0, 0.0], [100.0, 100.0, 0.0]])
    off = Fixed([[9.0, 9.0], [9.0, 9.0]], [[250.0, 250.0, 0.1], [5.0, 256.0, 0.3]])  # the second T about half out
    agent, pose = ViewGatedReader(main_r, off).read(torch.zeros(2, 3, 96, 96))
    assert torch.equal(agent, main_r.agent)
    assert torch.equal(pose[0], main_r.pose[0]) and torch.equal(pose[1], off.pose[1])
    with pytest.raises(ValueError, match="in_view must be in"):
        ViewGatedReader(main_r, off, in_view=0.0)

    out = tmp_path / "reader.pt"
    save_reader(StateReader(StateReaderConfig(width=8, keypoints=4, hidden=16)), out, {})

    def agent_with(*extra):
        args = plan_pusht.make_parser().parse_args(["--checkpoint", str(dream_checkpoint), "--device", "cpu", *extra])
        return plan_pusht.build_agent(args, torch.device("cpu"))[0]

    gated = agent_with("--off-table-reader", str(out)).reader
    assert isinstance(gated, RefinedReader) and isinstance(gated.reader, ViewGatedReader)
    assert gated.reader.off_table.fit_record == {}
    with pytest.raises(SystemExit, match="--off-table-reader reads beside the state reader; it needs --reader"):
        agent_with("--reader", "none", "--off-table-reader", str(out))
