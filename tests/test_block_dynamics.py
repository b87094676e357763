"""The block's learned contact dynamics: geometry, the contact mask, learning on tiny data, files, use in costs."""

import math

import numpy as np
import pytest
import torch

from hclsm.data.clips import PushTClips
from hclsm.geometry import (
    GOAL_POSE,
    TEE_RECTS,
    WALL_HIGH,
    WALL_LOW,
    tee_coverage,
    tee_distance,
    tee_keypoints,
    tee_polygons,
    to_block_frame,
)
from hclsm.training.checkpoint import CheckpointError
from hclsm.training.fit_block_dynamics import episodes_of, fit, held_out_errors, main, windows
from hclsm.world_model.block_dynamics import (
    DEFAULT_BLOCK_DYNAMICS,
    BlockDynamics,
    BlockDynamicsConfig,
    BlockPath,
    load_block_dynamics,
    save_block_dynamics,
    wall_clearance,
    wall_inputs,
)


def test_block_frame_and_distance_to_the_tee():
    """The T's world keypoints map back to gym_pusht's local corners at any pose; distances to the T by hand."""
    pose = torch.tensor([300.0, 200.0, 1.1], dtype=torch.float64)
    local = to_block_frame(pose, tee_keypoints(pose))
    torch.testing.assert_close(local, torch.as_tensor(TEE_RECTS.reshape(8, 2)))
    pts = torch.tensor([[0.0, -20.0],  # 20 below the bar
                        [0.0, 50.0],  # inside the stem
                        [100.0, 15.0],  # 40 right of the bar's end
                        [30.0, 60.0],  # 15 right of the stem
                        [63.0, 34.0]])  # off the bar's corner (60, 30): 3-4-5
    torch.testing.assert_close(tee_distance(pts), torch.tensor([20.0, 0.0, 40.0, 15.0, 5.0]))


def test_tee_coverage_matches_the_polygon_intersection_gym_pusht_measures():
    """gym_pusht's reward is area(block T & goal T) / area(goal T) (shapely polygons); tee_coverage computes it
    exactly, at poses from far off to on target and on it (where edges coincide), batched, in float32 too."""
    import shapely.geometry as sg
    import shapely.ops

    rng = np.random.default_rng(0)
    goal = torch.tensor(GOAL_POSE)
    union = lambda pose: shapely.ops.unary_union([sg.Polygon(p) for p in tee_polygons(pose)])  # noqa: E731
    g = union(GOAL_POSE)
    poses = GOAL_POSE + rng.normal(0, 1, (40, 3)) * np.array([30.0, 30.0, 0.5]) * rng.uniform(0, 1, (40, 1))
    poses[:5, 2] += np.pi / 2  # turned a quarter: other edges cross
    truth = np.array([union(p).intersection(g).area / g.area for p in poses])
    est = tee_coverage(torch.tensor(poses), goal).numpy()
    np.testing.assert_allclose(est, truth, atol=1e-9)
    assert truth.min() < 0.3 and truth.max() > 0.9  # the poses span the range
    assert tee_coverage(goal, goal).item() == pytest.approx(1.0, abs=1e-12)
    assert tee_coverage(torch.tensor([60.0, 60.0, 0.3], dtype=torch.float64), goal).item() == 0.0  # apart
    est32 = tee_coverage(torch.tensor(poses, dtype=torch.float32)[None].expand(3, -1, -1), goal.float())
    assert est32.shape == (3, 40)
    np.testing.assert_allclose(est32[1].numpy(), truth, atol=1e-4)


def test_an_untouched_block_stays_exactly_where_it_is_whatever_the_weights():
    torch.manual_seed(0)
    model = BlockDynamics(BlockDynamicsConfig(hidden=16, layers=1))
    for p in model.parameters():
        torch.nn.init.normal_(p)  # a network that moves everything it is asked about
    block = torch.tensor([[256.0, 256.0, 0.3]] * 2)
    far = torch.tensor([[100.0, 450.0], [256.0, 256.0 + 60.0]])  # far away; the second is inside the stem
    nxt = far + 3.0
    out = model(block, far, far, nxt, nxt)
    torch.testing.assert_close(out[0], block[0])
    assert (out[1] - block[1]).abs().max() > 1e-3  # in contact: it moves


def _noisy_fit() -> BlockDynamics:
    """A small fit with random weights whose steps move the block (a trained fit's last layer starts at 0)."""
    torch.manual_seed(0)
    model = BlockDynamics(BlockDynamicsConfig(hidden=16, layers=2))
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.3)
    return model


def _round_the_bar(K: int, H: int):
    """rollout's arguments for K agent paths of H steps round the T's bar at (256, 256): some steps touch it."""
    g = torch.Generator().manual_seed(K)
    path = 230.0 + 60.0 * torch.rand(K, H, 2, generator=g)
    return torch.tensor([256.0, 256.0, 0.3]), path[:, 0] - 2.0, path[:, 0] - 1.0, path, path + 3.0


def test_a_compiled_step_rolls_out_the_same_poses_and_compiles_twice_for_every_batch_size():
    """BlockDynamics.compile_step (CUDA planning's default): the same rollout, and one compile serves every K > 1
    (K = 1, a commitment check, is a second): slices of the agent path as step inputs would recompile at the first
    steps and at each new K, up to torch's limit, after which it runs eagerly (the "eager"-like CompileCounter
    backend here: tracing only)."""
    from torch._dynamo.testing import CompileCounter

    model = _noisy_fit()

    def case(K):
        return _round_the_bar(K, 10)

    with torch.no_grad():
        eager = {K: model.rollout(*case(K)) for K in (6, 9, 300, 1)}
        counter = CompileCounter()
        model.compile_step(backend=counter)
        for K, want in eager.items():
            torch.testing.assert_close(model.rollout(*case(K)), want)
        assert counter.frame_count == 2
        assert (eager[300][:, -1] - eager[300][:, 0]).abs().amax() > 1.0  # some candidates really push

        def broken(gm, example_inputs):  # a machine whose compiler does not work
            raise RuntimeError("no C compiler")

        model.compile_step(backend=broken)
        with pytest.warns(UserWarning, match="rolling out eagerly"):
            torch.testing.assert_close(model.rollout(*case(9)), eager[9])
        torch.testing.assert_close(model.rollout(*case(6)), eager[6])  # eager from then on, no second warning


def test_an_aoti_step_rolls_out_the_same_poses_at_its_batch_and_steps_eagerly_at_others(tmp_path, monkeypatch):
    """BlockDynamics.aoti_step (CPU planning's --aoti-dynamics): at its batch the AOTInductor package gives the
    eager rollout's poses (to float rounding); other batch sizes (the final choice's few plans) step eagerly and
    build nothing; a second model with the same weights loads the cached package instead of building it; a failed
    build warns and rolls out eagerly, leaving no file; a batch below 1 is refused by name. Built with frozen
    weights only (the autotuned micro-GEMMs add a minute)."""
    from hclsm import aoti

    monkeypatch.setattr(aoti, "AOTI_CONFIGS", {"freezing": True})
    model = _noisy_fit()

    def case(K):
        return _round_the_bar(K, 8)

    def same_weights():  # a fresh model (its own _step), not a copy of this one's packaged step
        twin = BlockDynamics(model.cfg)
        twin.load_state_dict(model.state_dict())
        return twin

    with torch.no_grad():
        eager = {K: model.rollout(*case(K)) for K in (12, 3)}
        assert (eager[12][:, -1] - eager[12][:, 0]).abs().amax() > 1.0  # some candidates really push
        model.aoti_step(12, cache=tmp_path)
        torch.testing.assert_close(model.rollout(*case(3)), eager[3], rtol=0, atol=0)  # eager: bit for bit
        assert list(tmp_path.iterdir()) == []
        torch.testing.assert_close(model.rollout(*case(12)), eager[12], rtol=1e-5, atol=1e-3)
        files = list(tmp_path.iterdir())
        assert [f.name.split("_")[:2] for f in files] == [["block", "dynamics"]] and files[0].name.startswith(
            "block_dynamics_12_")
        stamp = files[0].stat().st_mtime_ns
        twin = same_weights().aoti_step(12, cache=tmp_path)
        torch.testing.assert_close(twin.rollout(*case(12)), eager[12], rtol=1e-5, atol=1e-3)
        assert list(tmp_path.iterdir()) == files and files[0].stat().st_mtime_ns == stamp

        def broken(*args, **kwargs):  # a machine without a working C++ compiler
            raise RuntimeError("no C++ compiler")

        monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", broken)
        other = same_weights().aoti_step(12, cache=tmp_path / "elsewhere")
        with pytest.warns(UserWarning, match="rolling out eagerly"):
            torch.testing.assert_close(other.rollout(*case(12)), eager[12], rtol=0, atol=0)
        assert not (tmp_path / "elsewhere").exists() or list((tmp_path / "elsewhere").iterdir()) == []
    with pytest.raises(ValueError, match="batch must be >= 1 .* got 0"):
        model.aoti_step(0)


def test_wall_inputs_see_the_nearest_walls_the_same_way_from_every_side():
    """gym_pusht's table is square and its walls symmetric, so a pose turned a quarter about the table's centre
    faces the same walls: the block-frame wall inputs do not change. Clearances by hand: the T flat (bar up, stem
    down its y axis) at x = 80 has its bar's left end 60 px right of x = 20, 13 px from the left wall's face."""
    centre = (WALL_LOW + WALL_HIGH) / 2
    rng = np.random.default_rng(3)
    poses = torch.tensor(np.c_[rng.uniform(0, 512, (50, 2)), rng.uniform(-np.pi, np.pi, 50)], dtype=torch.float64)
    turned = poses.clone()  # (x, y) -> (c - (y - c), c + (x - c)), angle + pi / 2: the world turned a quarter
    turned[:, 0], turned[:, 1] = centre - (poses[:, 1] - centre), centre + (poses[:, 0] - centre)
    turned[:, 2] += math.pi / 2
    torch.testing.assert_close(wall_inputs(turned), wall_inputs(poses))
    torch.testing.assert_close(wall_clearance(turned), wall_clearance(poses))
    flat = torch.tensor([80.0, 256.0, 0.0], dtype=torch.float64)
    assert wall_clearance(flat).item() == pytest.approx(80.0 - 60.0 - WALL_LOW)
    through = torch.tensor([500.0, 256.0, 0.0], dtype=torch.float64)
    assert wall_clearance(through).item() == pytest.approx(WALL_HIGH - 560.0)  # the bar's end 56 px through
    x = wall_inputs(flat)
    # the left wall's normal, +x, at 13 of the 90 px over which it fades; the bottom wall's too far to show
    torch.testing.assert_close(x[:4], torch.tensor([1.0 - 13.0 / 90.0, 0.0, 0.0, 0.0], dtype=torch.float64))
    assert (wall_inputs(torch.tensor([256.0, 200.0, 0.7], dtype=torch.float64))[:4] == 0).all()  # mid-table
    near = wall_inputs(flat, range_px=10.0)  # 13 px is out of a 10 px range: no normal, clearances clipped at 10
    assert (near[:4] == 0).all() and near[4:].max().item() == pytest.approx(10.0 / 60.0)
    # a wall-blind file keeps its 14 inputs; the wall-aware network takes 34
    assert BlockDynamics(BlockDynamicsConfig(hidden=8, layers=1)).mlp[0].in_features == 14
    assert BlockDynamics(BlockDynamicsConfig(hidden=8, layers=1, walls=True)).mlp[0].in_features == 34


def test_block_dynamics_learn_pushes_on_tiny_data(tiny_dataset):
    """On the 6-episode dataset, 400 steps take the one-step error of pushed steps well under copy-last's
    (the untrained model is copy-last exactly: its output layer starts at zero)."""
    eps = episodes_of(PushTClips.open(tiny_dataset[0]))
    train, val = eps[:5], eps[5:]
    torch.manual_seed(0)
    model = BlockDynamics(BlockDynamicsConfig(hidden=64, layers=2))
    one, long = windows(val + train, 1), windows(val + train, 25, stride=5)
    before = held_out_errors(model, one, long)
    assert before["step1_px"] == pytest.approx(before["step1_copy_px"])
    assert before["step1_copy_px"] > 1.0  # the data has pushes
    fit(model, windows(train, 4), steps=400, batch=64, lr=3e-3)
    after = held_out_errors(model, windows(val, 1), windows(val, 25, stride=5))
    assert after["step1_px"] < 0.7 * after["step1_copy_px"], after
    assert after["missed_push_frac"] < 0.05


def test_held_out_errors_single_out_windows_through_a_wall():
    """`step25_through_px`: the 25-step error over the windows whose T goes 15 px or more through a wall, here for
    the untrained model (copy-last exactly) on one window mid-table (30 px of motion) and one that carries the T's
    bar 47 px through the wall x = 7 (100 px)."""
    t = torch.linspace(0.0, 1.0, 26)[:, None]
    mid = torch.tensor([256.0, 256.0, 0.0]) + t * torch.tensor([30.0, 0.0, 0.0])
    wall = torch.tensor([120.0, 256.0, 0.0]) + t * torch.tensor([-100.0, 0.0, 0.0])
    block = torch.stack([mid, wall])
    agent, action = torch.full((2, 27, 2), 450.0), torch.full((2, 25, 2), 450.0)
    assert wall_clearance(wall).amin().item() == pytest.approx(20.0 - 60.0 - WALL_LOW)
    long = {"block": block, "agent": agent, "action": action}
    one = {"block": block[:, :2], "agent": agent[:, :3], "action": action[:, :1]}
    h = held_out_errors(BlockDynamics(BlockDynamicsConfig(hidden=8, layers=1)), one, long)
    assert h["step25_through_windows"] == 1
    assert h["step25_through_px"] == pytest.approx(100.0, rel=1e-4)
    assert h["step25_px"] == pytest.approx(65.0, rel=1e-4)


def test_fit_cli_reads_a_states_only_dataset(tmp_path):
    """`generate --no-images` -> fit_block_dynamics: no video decoded, no frame cache built."""
    from hclsm.data.generate import main as generate

    data = tmp_path / "states"
    generate(["--out", str(data), "--episodes", "4", "--episode-len", "30", "--seed", "5", "--workers", "1",
              "--no-images", "--policy-mix", "pusher=1"])
    out = tmp_path / "bd.pt"
    record = main(["--data", str(data), "--out", str(out), "--steps", "10", "--hidden", "16", "--layers", "1",
                   "--eval-every", "10", "--walls"])
    assert record["train_windows"] > 0
    assert not (data / "hclsm_cache").exists()  # nothing decoded
    model = load_block_dynamics(out)
    assert model.fit_record["steps"] == 10 and model.cfg.walls


def test_fit_cli_writes_a_file_that_loads_and_refuses_bad_input(tiny_dataset, tmp_path):
    out = tmp_path / "bd.pt"
    record = main(["--data", str(tiny_dataset[0]), "--out", str(out), "--steps", "20", "--unroll", "2",
                   "--hidden", "32", "--layers", "1", "--eval-every", "10"])
    assert out.exists() and out.with_suffix(".png").exists()
    assert [h["step"] for h in record["history"]] == [0, 10, 20]
    model = load_block_dynamics(out)
    assert model.cfg.hidden == 32 and model.fit_record["steps"] == 20
    with pytest.raises(SystemExit, match="--unroll 0: must be >= 1"):
        main(["--data", str(tiny_dataset[0]), "--out", str(tmp_path / "x.pt"), "--unroll", "0"])
    with pytest.raises(SystemExit, match="use --unroll below the episode length"):
        main(["--data", str(tiny_dataset[0]), "--out", str(tmp_path / "x.pt"), "--unroll", "500"])
    with pytest.raises(SystemExit, match="--wall-range-px 0.0: must be > 0"):
        main(["--data", str(tiny_dataset[0]), "--out", str(tmp_path / "x.pt"), "--walls", "--wall-range-px", "0"])
    with pytest.raises(SystemExit, match="--device gpu0"):
        main(["--data", str(tiny_dataset[0]), "--out", str(tmp_path / "x.pt"), "--device", "gpu0"])
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit, match="no CUDA device here; use --device cpu"):
            main(["--data", str(tiny_dataset[0]), "--out", str(tmp_path / "x.pt"), "--device", "cuda"])
    assert not (tmp_path / "x.pt").exists()  # nothing half-written


def test_block_dynamics_files_are_checked(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist; fit one"):
        load_block_dynamics(tmp_path / "missing.pt")
    good = tmp_path / "good.pt"
    save_block_dynamics(BlockDynamics(BlockDynamicsConfig(hidden=8, layers=1)), good, {"steps": 0})
    (tmp_path / "cut.pt").write_bytes(good.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="truncated"):
        load_block_dynamics(tmp_path / "cut.pt")
    torch.save({"format": "hclsm-state-reader-v1"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a block-dynamics file"):
        load_block_dynamics(tmp_path / "other.pt")


def test_costs_take_the_block_from_the_block_path_when_given(dream_checkpoint):
    """With a block path and an agent path, GoalCost's pose term is the path's last pose against the goal
    (not the pose head's) and TaskCost's coverage is the rolled poses'; BlockPath rolls the dynamics from its present; a CUDA graph's copy helpers see
    BlockPath's tensors, so each replan's present reaches a recorded graph."""
    from hclsm.planners.costs import GoalCost, PlannedActions, TaskCost, p2_cost, pose_distance
    from hclsm.planners.cuda_graph import _clone, _tensors
    from hclsm.training.checkpoint import load_model

    model = load_model(dream_checkpoint)
    st = model.observe(torch.full((1, 1, 3, 96, 96), 1.0))
    actions = torch.tensor([[[0.1, 0.2]] * 3, [[-0.4, 0.0]] * 3])
    traj = model.rollout(st.index(torch.zeros(2, dtype=torch.long)), actions)
    torch.manual_seed(1)
    dyn = BlockDynamics(BlockDynamicsConfig(hidden=16, layers=1))
    torch.nn.init.normal_(dyn.mlp[-1].weight, std=0.1)

    def cost(block_x):
        p = model.normalizer.unnormalize(torch.tensor([0.0, 0.0]))
        path = lambda a: a  # noqa: E731  (the agent is at its target)
        goal = torch.tensor([256.0, 256.0, math.pi / 4])
        return GoalCost(model, goal_slots=st.slots[0], goal_alive=st.alive[0], goal_agent=torch.zeros(2),
                        goal_pose=goal, w_slots=0.0, w_agent=0.0, agent_path=path,
                        block_path=BlockPath(dyn, torch.tensor([block_x, 250.0, 0.2]), p, p))

    first, second = cost(240.0), cost(330.0)
    with torch.no_grad():
        px = model.normalizer.unnormalize(actions)
        blocks = dyn.rollout(second.block_path.block_now, second.block_path.p_prev, second.block_path.p_now, px, px)
        torch.testing.assert_close(second(traj), 0.02 * pose_distance(blocks[:, -1], second.goal_pose))
        # TaskCost (P2) scores the same poses, its coverage from their geometry (not the reward head)
        task = TaskCost(model, agent_path=second.agent_path, block_path=second.block_path)
        goal = task.goal_pose
        approach = (px[:, -1] - blocks[:, -1, :2]).norm(dim=-1) / 256.0
        torch.testing.assert_close(task(traj), p2_cost(pose_distance(blocks, goal), tee_coverage(blocks, goal))
                                   + 0.5 * approach)
        # it reads the actions alone, so the planner may skip imagining: the same cost from PlannedActions
        assert not task.reads_imagination
        torch.testing.assert_close(task(PlannedActions(actions)), task(traj))
        assert TaskCost(model, agent_path=second.agent_path).reads_imagination  # the pose head: imagines
        recorded = _clone(first, torch.device("cpu"))
        for dst, src in zip(_tensors(recorded), _tensors(second), strict=True):
            if dst is not None:
                dst.copy_(src)
        torch.testing.assert_close(recorded(traj), second(traj))
        assert not torch.allclose(first(traj), second(traj))


def test_plan_pusht_needs_the_reader_and_agent_dynamics_for_block_dynamics(dream_checkpoint, tmp_path):
    from agents import plan_pusht

    bd = tmp_path / "bd.pt"
    save_block_dynamics(BlockDynamics(BlockDynamicsConfig(hidden=8, layers=1)), bd, {})
    args = plan_pusht.make_parser().parse_args(["--checkpoint", str(dream_checkpoint), "--reader", "none",
                                                "--block-dynamics", str(bd), "--device", "cpu"])
    with pytest.raises(SystemExit, match="needs --reader and --agent-dynamics"):
        plan_pusht.build_agent(args, torch.device("cpu"))
    args = plan_pusht.make_parser().parse_args(["--checkpoint", str(dream_checkpoint), "--block-dynamics",
                                                str(tmp_path / "nope.pt"), "--device", "cpu"])
    with pytest.raises(SystemExit, match="does not exist"):
        plan_pusht.build_agent(args, torch.device("cpu"))
    # the default (the shipped file) is on with the reader and the agent dynamics, and off without them
    args = plan_pusht.make_parser().parse_args(["--checkpoint", str(dream_checkpoint), "--device", "cpu"])
    assert plan_pusht.build_agent(args, torch.device("cpu"))[0].block_dynamics is not None
    args = plan_pusht.make_parser().parse_args(["--checkpoint", str(dream_checkpoint), "--reader", "none",
                                                "--device", "cpu"])
    assert plan_pusht.build_agent(args, torch.device("cpu"))[0].block_dynamics is None


def test_block_step_floor_benchmark_finds_the_simulator_nearly_deterministic(tiny_dataset, tmp_path):
    """benchmarks/block_step_floor.py: a restored state stepped again lands near the recorded next pose (pymunk's
    contact caches are all it loses), far nearer than copy-last; the learned model's row is there beside it."""
    from benchmarks.block_step_floor import main as floor

    rows = floor(["--data", str(tiny_dataset[0]), "--out", str(tmp_path)])["rows"]
    exact, copy = rows["simulator, restored state"], rows["copy-last"]
    assert exact["steps"] == copy["steps"] > 0
    assert exact["median_px"] < 0.1 * copy["median_px"], rows
    assert rows["simulator, block velocity zeroed"]["mean_px"] >= exact["mean_px"] - 1e-9
    assert (tmp_path / "block_step_floor.md").exists()


def test_near_goal_benchmark_bins_windows_and_scores_the_shipped_fit_above_copy_last(tiny_dataset, tmp_path):
    """benchmarks/block_dynamics_near_goal.py: every moving window lands in one start-coverage bin, and the
    shipped fit is nearer the true pose than copy-last and mostly gets the coverage change's sign right; a fit
    file that is not one is refused by name."""
    from benchmarks.block_dynamics_near_goal import main as near_goal

    rows = near_goal(["--data", str(tiny_dataset[0]), "--fits", str(DEFAULT_BLOCK_DYNAMICS), "--out", str(tmp_path)])["rows"]
    assert sum(r["windows"] for r in rows) > 0
    n = sum(r["windows"] for r in rows)
    model = sum(r["block_dynamics_px"] * r["windows"] for r in rows) / n
    copy = sum(r["copy_px"] * r["windows"] for r in rows) / n
    assert model < 0.6 * copy, rows
    signs = [(r["block_dynamics_sign"], r["moved_windows"]) for r in rows if r["block_dynamics_sign"] is not None]
    assert sum(s * m for s, m in signs) / sum(m for _, m in signs) > 0.7, rows
    assert (tmp_path / "block_dynamics_near_goal.md").exists()
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit, match="bad.pt"):
        near_goal(["--data", str(tiny_dataset[0]), "--fits", str(bad), "--out", str(tmp_path)])


def test_held_out_benchmark_tables_each_fit_on_each_dataset(tiny_dataset, tmp_path):
    """benchmarks/block_dynamics_held_out.py: one row per (dataset, fit), the shipped fit under copy-last at one
    step, the numbers fit_block_dynamics' held_out_errors gives; a file that is not a fit is refused by name."""
    from benchmarks.block_dynamics_held_out import main as held_out

    rows = held_out(["--data", str(tiny_dataset[0]), "--fits", str(DEFAULT_BLOCK_DYNAMICS), "--out", str(tmp_path)])
    assert len(rows) == 1 and rows[0]["step1_px"] < 0.6 * rows[0]["step1_copy_px"], rows
    eps = episodes_of(PushTClips.open(tiny_dataset[0]))
    direct = held_out_errors(load_block_dynamics(DEFAULT_BLOCK_DYNAMICS), windows(eps, 1), windows(eps, 25, stride=5))
    assert rows[0]["step25_px"] == pytest.approx(direct["step25_px"])
    assert (tmp_path / "block_dynamics_held_out.md").exists()
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(SystemExit, match="bad.pt"):
        held_out(["--data", str(tiny_dataset[0]), "--fits", str(bad), "--out", str(tmp_path)])
