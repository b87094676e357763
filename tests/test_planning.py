"""Planners, the MPC agent, the dream env and the evaluation protocols."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import hclsm  # noqa: F401  (registers HCLSM-Dream-PushT)
from hclsm.config import HCLSMConfig
from hclsm.data.clips import PushTClips
from hclsm.eval import protocols
from hclsm.planners import CEM, MPPI, PlannerConfig
from hclsm.planners.costs import p2_cost, slot_set_distance
from hclsm.world_model.model import HCLSM


def _quadratic(target):
    def cost(actions):  # (K, L, 2)
        return ((actions - target) ** 2).sum((1, 2))
    return cost


@pytest.mark.parametrize("planner", [CEM, MPPI])
def test_planners_find_the_optimum_of_a_quadratic(planner):
    target = torch.tensor([0.3, -0.6])
    p = planner(PlannerConfig(samples=200, iterations=15, elites=20, horizon=3, frameskip=2))
    best = p.plan(_quadratic(target))
    assert best.shape == (3, 2)
    assert (best - target).abs().max() < 0.05


def _double_integrator_cost(actions):
    """Point mass: velocity += a; cost = distance of the final position to (0.8, -0.5) + effort."""
    vel = torch.cumsum(actions * 0.1, 1)
    pos = torch.cumsum(vel, 1)
    return ((pos[:, -1] - torch.tensor([0.8, -0.5])) ** 2).sum(-1) + 0.01 * (actions ** 2).sum((1, 2))


def test_cem_beats_random_shooting_on_the_same_budget():
    cfg = PlannerConfig(samples=64, iterations=8, elites=8, horizon=6, frameskip=2, seed=1)
    cem = CEM(cfg)
    cem.plan(_double_integrator_cost)
    shoot = CEM(PlannerConfig(samples=64 * 8, iterations=1, elites=8, horizon=6, frameskip=2, seed=1))
    shoot.plan(_double_integrator_cost)
    assert cem.last_cost < 0.5 * shoot.last_cost, (cem.last_cost, shoot.last_cost)


def test_iterate_on_the_draws_plan_makes_is_plan():
    """CEM.plan is CEM.iterate on one draw per iteration; GraphedPlan (CUDA) runs iterate on draws made in one call."""
    cfg = PlannerConfig(samples=32, iterations=5, elites=4, horizon=3, frameskip=2)

    def cost(a):
        return ((a - 0.3) ** 2).sum((1, 2))

    cem, again = CEM(cfg), CEM(cfg)
    cem.reset(7)
    best = cem.plan(cost)
    again.reset(7)
    b, c, m = again.iterate(cost, torch.zeros(3, 2), torch.stack(list(again._draws((3, 2)))))
    assert torch.equal(best, b) and torch.equal(cem.mean, m) and cem.last_cost == float(c)
    assert again.noise((3, 2)).shape == (5, 32, 3, 2)
    assert (best - 0.3).abs().max() < (torch.zeros(3, 2) - 0.3).abs().max()  # it searched


def test_warm_start_shifts_the_previous_plan():
    p = CEM(PlannerConfig(horizon=4))
    p.mean = torch.arange(8.0).reshape(4, 2)
    ws = p.warm_start(1)
    assert torch.equal(ws[:3], p.mean[1:]) and torch.equal(ws[3], p.mean[3])


def test_slot_set_distance_ignores_slot_order():
    g = torch.randn(4, 8)
    perm = g[[2, 0, 3, 1]][None]
    other = torch.randn(1, 4, 8)
    alive = torch.ones(4)
    assert float(slot_set_distance(perm, g, alive)) < 1e-5
    assert float(slot_set_distance(other, g, alive)) > 0.1


def test_p2_cost_scores_the_best_step_and_rewards_success():
    # (a) passes through the goal and drifts off; (b) creeps closer and ends nearer than (a) ends
    dist = torch.tensor([[80.0, 5.0, 60.0], [80.0, 50.0, 30.0]], dtype=torch.float64)
    cov = torch.tensor([[0.2, 0.96, 0.4], [0.2, 0.5, 0.7]], dtype=torch.float64)
    c = p2_cost(dist, cov)
    assert c[0] < c[1] - 5.0  # the success bonus (10) is what separates them
    # the last step breaks ties between equal peaks
    c2 = p2_cost(torch.tensor([[5.0, 60.0], [5.0, 20.0]]), torch.tensor([[0.96, 0.1], [0.96, 0.6]]))
    assert c2[1] < c2[0]


def test_p2_cost_success_threshold_is_an_option_of_the_cost_and_the_cli(dream_checkpoint):
    """A plan predicted at 0.96 coverage earns the success bonus at P2's 0.95 and not at 0.97; TaskCost passes
    its success_coverage on, and plan_pusht's --success-coverage reaches the cost or is refused with the range."""
    import argparse
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from agents.plan_pusht import ModelAgent, coverage_fraction
    from hclsm.training.checkpoint import load_model

    dist, cov = torch.tensor([[5.0, 5.0], [5.0, 5.0]]), torch.tensor([[0.96, 0.96], [0.94, 0.94]])
    at95, at97 = p2_cost(dist, cov), p2_cost(dist, cov, success=0.97)
    assert at95[1] - at95[0] > 10.0  # 0.96 passes 0.95: the bonus
    assert at97[1] - at97[0] == pytest.approx(2.2 * 0.02, abs=1e-5)  # only the coverage terms differ
    assert coverage_fraction("0.97") == 0.97
    for bad in ("1.2", "0.1", "x", "nan"):
        with pytest.raises(argparse.ArgumentTypeError, match=r"not a coverage in \[0.5, 1\]"):
            coverage_fraction(bad)
    agent = ModelAgent(load_model(dream_checkpoint), CEM(PlannerConfig(samples=8, iterations=1, elites=2)), "p2",
                       torch.device("cpu"), task_cost={"success_coverage": 0.97})
    assert agent._make_cost(None).success_coverage == 0.97


def test_an_episode_plans_the_same_whatever_ran_before_it():
    """The planners' noise is reseeded from (planner seed, episode) at each reset: P2 seed 1001 plays the same
    actions after seed 1000 in one process as alone (so runs split over processes equal one run), and CEM plans
    the same after other plans; a different episode gets different noise."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from agents.plan_pusht import RandomAgent
    from hclsm.eval import protocols

    both = protocols.run_p2(RandomAgent(3), [1000, 1001], max_steps=8)
    alone = protocols.run_p2(RandomAgent(3), [1001], max_steps=8)
    assert both[1].coverage == alone[0].coverage and both[1].sum_reward == alone[0].sum_reward

    def cost(a):
        return ((a - 0.3) ** 2).sum((1, 2))

    cem = CEM(PlannerConfig(samples=16, iterations=2, elites=4, horizon=3))
    cem.reset(episode=7)
    first = cem.plan(cost)
    cem.plan(cost)  # more draws from the stream
    cem.reset(episode=7)
    assert torch.equal(cem.plan(cost), first)
    cem.reset(episode=8)
    assert not torch.equal(cem.plan(cost), first)


def test_p2_seeds_splits_the_seeds_into_consecutive_ranges():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from p2_seeds import ranges

    assert ranges(1000, 20, 3) == [(1000, 7), (1007, 7), (1014, 6)]
    assert ranges(1000, 2, 16) == [(1000, 1), (1001, 1)]  # never an empty range
    assert sum(n for _, n in ranges(5, 41, 16)) == 41


def test_p2_seeds_merges_disjoint_results_in_seed_order_and_refuses_overlaps(tmp_path):
    import json
    from dataclasses import asdict

    from benchmarks.p2_seeds import main

    def results(path, seeds, wins):
        eps = [asdict(protocols.EpisodeResult(i, s in wins, 300, 1.0 if s in wins else 0.5, 10.0, [0.1], [0.2],
                                              {"seed": s})) for i, s in enumerate(seeds)]
        path.write_text(json.dumps({"episodes": eps}))
        return str(path)

    a, b = results(tmp_path / "a.json", [1002, 1003], {1003}), results(tmp_path / "b.json", [1000, 1001], {1000})
    summary = main(["--out", str(tmp_path / "m"), "--merge", a, b])
    merged = json.loads((tmp_path / "m" / "results.json").read_text())
    assert [e["extra"]["seed"] for e in merged["episodes"]] == [1000, 1001, 1002, 1003]
    assert [e["index"] for e in merged["episodes"]] == [0, 1, 2, 3]
    assert summary["success_rate"] == 0.5 and summary["avg_max_reward"] == 0.75 and summary["seeds"] == [1000, 1003]
    assert (tmp_path / "m" / "solved.png").stat().st_size > 0  # the solved-by-step plot
    with pytest.raises(SystemExit, match="seed 1000 is in both"):
        main(["--out", str(tmp_path / "m2"), "--merge", b, b])
    with pytest.raises(SystemExit, match="no such file"):
        main(["--out", str(tmp_path / "m3"), "--merge", str(tmp_path / "nope.json")])


def test_p2_compare_pairs_seeds_and_tests_the_seeds_solved_by_one_run_alone(tmp_path, capsys):
    import json
    from dataclasses import asdict

    from benchmarks.p2_compare import main, sign_test

    def results(path, rewards):  # {seed: max reward}; solved at 1.0
        eps = [asdict(protocols.EpisodeResult(i, r == 1.0, 300, r, 10.0, [0.1], [0.2], {"seed": s}))
               for i, (s, r) in enumerate(rewards.items())]
        path.write_text(json.dumps({"episodes": eps}))
        return str(path)

    a = results(tmp_path / "a.json", {1000: 1.0, 1001: 0.5, 1002: 0.5, 1003: 0.9, 1004: 1.0})
    b = results(tmp_path / "b.json", {1001: 1.0, 1002: 1.0, 1003: 0.7, 1004: 1.0, 1000: 0.8, 1009: 1.0})
    r = main([a, b])
    assert (r["seeds"], r["left_out"], r["solved_a"], r["solved_b"]) == (5, 1, 2, 3)
    assert r["b_only"] == [1001, 1002] and r["a_only"] == [1000]
    assert r["sign_test_p"] == 1.0  # 2 against 1: P(X <= 1 | n = 3) * 2 = 1
    assert r["score"] == "max_reward" and abs(r["diff"] - (-0.2 + 0.5 + 0.5 - 0.2 + 0.0) / 5) < 1e-12
    assert "B alone: 2 [1001, 1002]" in capsys.readouterr().out
    assert abs(sign_test(16, 8) - 0.1516) < 1e-4 and sign_test(5, 0) == 0.0625 and sign_test(0, 0) == 1.0
    other = results(tmp_path / "c.json", {2000: 1.0})
    with pytest.raises(SystemExit, match="share no seed"):
        main([a, other])
    with pytest.raises(SystemExit, match="no such file"):
        main([a, str(tmp_path / "nope.json")])
    # P1: pairs keyed by (episode, start), a run given in parts, the final distance compared
    def p1(path, finals):  # {(episode, start): final distance}; solved below 1
        eps = [asdict(protocols.EpisodeResult(i, d < 1, 50, 0.0, 0.0, [], [], {"episode": k[0], "start": k[1],
                                                                                "final_distance": d}))
               for i, (k, d) in enumerate(finals.items())]
        path.write_text(json.dumps({"episodes": eps}))
        return str(path)

    a1, a2 = p1(tmp_path / "p1a.json", {(0, 5): 2.0, (0, 9): 0.5}), p1(tmp_path / "p1b.json", {(3, 1): 3.0})
    b1 = p1(tmp_path / "p1c.json", {(0, 5): 0.8, (0, 9): 0.7, (3, 1): 1.5})
    r = main([f"{a1},{a2}", b1])
    assert (r["seeds"], r["solved_a"], r["solved_b"], r["b_only"]) == (3, 1, 2, [(0, 5)]) and r["score"] == "final_distance"
    assert abs(r["diff"] - (-1.2 + 0.2 - 1.5) / 3) < 1e-12
    with pytest.raises(SystemExit, match="in the run twice"):
        main([f"{a1},{a1}", b1])
    (tmp_path / "bad.json").write_text(json.dumps({"episodes": [{"index": 0, "extra": {}}]}))
    with pytest.raises(SystemExit, match="neither a reset seed"):
        main([str(tmp_path / "bad.json"), b1])


def test_contact_gate_keeps_an_untouched_block_where_it_is():
    from shapely.geometry import Point, Polygon

    from hclsm.geometry import tee_outline, tee_polygons
    from hclsm.planners.costs import contact_gate, gated_pose

    block = torch.tensor([256.0, 256.0, 0.7], dtype=torch.float64)
    pts = tee_outline(block)
    assert pts.shape == (32, 2)
    boundary = Polygon(tee_polygons(block.numpy())[0]).boundary.union(Polygon(tee_polygons(block.numpy())[1]).boundary)
    assert max(boundary.distance(Point(*p)) for p in pts.numpy()) < 1e-9  # every point on an edge
    # path 0 stays 200 px away; path 1 passes 10 px from a corner at step 2 and leaves again
    corner = pts[0]
    far = corner + torch.tensor([200.0, 200.0], dtype=torch.float64)
    path = torch.stack([far.expand(4, 2), torch.stack([far, far, corner + 10.0 / 2 ** 0.5, far])])
    g = contact_gate(path, block, radius_px=45.0)
    assert g[0].max() < 1e-6
    assert g[1, :2].max() < 1e-6 and g[1, 2:].min() > 0.99  # touched at step 2: moved from then on
    pose = torch.tensor([[300.0, 200.0, 0.7 + 2 * np.pi - 0.1]], dtype=torch.float64)
    torch.testing.assert_close(gated_pose(pose, block, torch.zeros(1)), block[None])
    moved = gated_pose(pose, block, torch.full((1,), 0.5))
    torch.testing.assert_close(moved, torch.tensor([[278.0, 228.0, 0.65]], dtype=torch.float64))  # angle wrapped


def test_planner_config_rejects_bad_sizes():
    with pytest.raises(ValueError, match="elites"):
        PlannerConfig(samples=10, elites=20)
    with pytest.raises(ValueError, match="horizon"):
        PlannerConfig(horizon=0)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="init_std and min_std must be > 0"):
            PlannerConfig(init_std=bad)


def test_plan_pusht_refuses_bad_planner_sizes_with_the_value(dream_checkpoint):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from agents import plan_pusht

    for extra, msg in ((["--init-std", "-1"], "init_std and min_std must be > 0, got -1.0"),
                       (["--samples", "0"], "planner samples must be >= 1, got 0"),
                       (["--cuda-graph"], "--cuda-graph and --graph-plan need a CUDA device, got --device cpu"),
                       (["--graph-plan"], "--cuda-graph and --graph-plan need a CUDA device, got --device cpu")):
        args = plan_pusht.make_parser().parse_args(["--checkpoint", str(dream_checkpoint), "--device", "cpu", *extra])
        with pytest.raises(SystemExit, match=msg):
            plan_pusht.build_agent(args, torch.device("cpu"))


def test_plan_pusht_aoti_dynamics_gives_each_block_fit_a_packaged_step_at_the_search_batch(dream_checkpoint):
    """--aoti-dynamics (CPU; P1's default there): every block-dynamics fit of the P1 agent rolls out through
    BlockDynamics.aoti_step at the planner's sample count (built lazily, so nothing is built here); with
    --no-aoti-dynamics, and in P2 by default, they step eagerly."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from agents import plan_pusht

    for extra, packaged in ((["--protocol", "p1", "--aoti-dynamics"], True), (["--protocol", "p1"], True),
                            (["--protocol", "p1", "--no-aoti-dynamics"], False), (["--protocol", "p2"], False),
                            (["--protocol", "p2", "--aoti-dynamics"], True)):
        args = plan_pusht.make_parser().parse_args(["--checkpoint", str(dream_checkpoint), "--device", "cpu",
                                                    "--samples", "7", "--elites", "3", *extra])
        agent, _ = plan_pusht.build_agent(args, torch.device("cpu"))
        fits = agent.block_dynamics if isinstance(agent.block_dynamics, tuple) else (agent.block_dynamics,)
        assert fits and all(f is not None for f in fits)
        for fit in fits:
            assert fit._step.__qualname__.startswith("BlockDynamics.aoti_step") == packaged
            assert (fit._step == fit.forward) == (not packaged)


def test_p1_pairs_are_deterministic_for_a_seed(tiny_dataset):
    clips = PushTClips.open(tiny_dataset[0])
    a, b = protocols.p1_pairs(clips, 5, seed=3), protocols.p1_pairs(clips, 5, seed=3)
    c = protocols.p1_pairs(clips, 5, seed=4)
    assert [(p.episode, p.start) for p in a] == [(p.episode, p.start) for p in b]
    assert [(p.episode, p.start) for p in a] != [(p.episode, p.start) for p in c]
    for p in a:
        assert np.array_equal(p.goal_state, clips.episode(p.episode)["env_state"][p.start + 25])


def test_wilson_interval():
    lo, hi = protocols.wilson(37, 50)
    assert lo == pytest.approx(0.604, abs=2e-3) and hi == pytest.approx(0.841, abs=2e-3)


def test_oracle_solves_the_p1_pairs_it_is_given(tiny_dataset):
    pairs = protocols.p1_pairs(PushTClips.open(tiny_dataset[0]), 5, seed=0)
    from hclsm.envs.oracle import OracleMPC

    # 128 x 4: at 64 x 3 the oracle solved 2, 5 and 5 of these 5 pairs with planner seeds 0, 1 and 2 (each pair's
    # noise seeded from the pair since 2026-12-17); 128 x 4 solved 5 of 5 with each of seeds 0, 1 and 2 (2026-12-19).
    # The bar is >= 0.9 on a small sample: on 5 pairs, all of them.
    res = protocols.run_p1(OracleMPC(CEM(PlannerConfig(samples=128, iterations=4, elites=16)), mode="goal"), pairs)
    assert sum(r.success for r in res) / len(res) >= 0.9, [(r.success, r.steps) for r in res]
    for r in res:  # the recorded errors agree with the success test
        inside = r.extra["final_position_error_px"] < 20 and r.extra["final_angle_error_deg"] < 20
        assert inside == r.success, r.extra
    s = protocols.summarize(res, "p1")
    assert s["mean_final_distance"] < s["mean_start_distance"], s
    lat = [x for r in res for x in r.latencies]
    assert s["latency_median_s"] == pytest.approx(float(np.median(lat))) and len(lat) > 1


def test_oracle_solves_a_p2_episode_and_commits_to_the_successful_plan():
    """Seed 1003 with the P2 oracle design (best-step cost + commit; 20/20 on seeds 1000-1019 in
    benchmarks/results, 2026-12-13) succeeds in ~42 steps; the last plan is executed to its success step."""
    from hclsm.envs.oracle import OracleMPC

    agent = OracleMPC(CEM(PlannerConfig(samples=64, iterations=3, elites=8, horizon=8, frameskip=5)))
    (res,) = protocols.run_p2(agent, [1003], max_steps=100)
    assert res.success and res.max_reward == 1.0, (res.steps, res.max_reward)
    assert res.steps > 5 * len(res.latencies)  # at least one plan ran past the usual 5-step block


@pytest.mark.parametrize("obs_type", ["pixels_agent_pos", "latent"])
def test_dream_env_passes_gymnasium_and_sb3_checkers(dream_checkpoint, obs_type):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make("HCLSM-Dream-PushT", checkpoint=dream_checkpoint, obs_type=obs_type, device="cpu")
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=False)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    obs, r, term, trunc, info = env.step(np.array([200.0, 300.0], np.float32))
    assert 0.0 <= r <= 1.0 and env.observation_space.contains(obs)


def test_dream_env_rejects_bad_actions(dream_checkpoint):
    env = gym.make("HCLSM-Dream-PushT", checkpoint=dream_checkpoint, device="cpu").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 1.0]))
    with pytest.raises(ValueError, match="ClipAction"):
        env.step(np.array([600.0, 1.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match=r"\(T, 96, 96, 3\)"):
        env.reset(options={"frames": np.zeros((2, 64, 64, 3), np.uint8)})


def test_vector_env_equals_single_envs(dream_checkpoint):
    n = 3
    venv = gym.make_vec("HCLSM-Dream-PushT", num_envs=n, vectorization_mode="vector_entry_point",
                        checkpoint=dream_checkpoint, obs_type="latent", device="cpu")
    singles = [gym.make("HCLSM-Dream-PushT", checkpoint=dream_checkpoint, obs_type="latent", device="cpu")
               for _ in range(n)]
    vo, _ = venv.reset(seed=10)
    so = [e.reset(seed=10 + i)[0] for i, e in enumerate(singles)]
    np.testing.assert_allclose(vo, np.stack(so), atol=1e-4)
    rng = np.random.default_rng(0)
    for _ in range(4):
        acts = rng.uniform(0, 512, (n, 2)).astype(np.float32)
        vo, vr, _, _, _ = venv.step(acts)
        outs = [e.step(acts[i]) for i, e in enumerate(singles)]
        np.testing.assert_allclose(vo, np.stack([o[0] for o in outs]), atol=1e-4)
        np.testing.assert_allclose(vr, [o[1] for o in outs], atol=1e-5)


def test_vector_env_after_one_autoreset_continues_like_a_fresh_single_env(dream_checkpoint):
    # env 0 truncates and autoresets while env 1 runs on: its L1/L2 history must be empty, not zeros
    kw = dict(checkpoint=dream_checkpoint, obs_type="latent", device="cpu")
    venv = gym.make_vec("HCLSM-Dream-PushT", num_envs=2, vectorization_mode="vector_entry_point",
                        max_episode_steps=50, **kw)
    core = venv.unwrapped.core
    context = core.context
    core.context = lambda rng, seed, options: context(rng, 5 if seed is None else seed, options)  # autoreset: seed 5
    single = gym.make("HCLSM-Dream-PushT", **kw)
    venv.reset(seed=10)
    rng = np.random.default_rng(0)
    for _ in range(3):
        venv.step(rng.uniform(0, 512, (2, 2)).astype(np.float32))
    venv.unwrapped.t[0] = 49  # env 0 truncates on the next step
    vo, _, _, trunc, _ = venv.step(rng.uniform(0, 512, (2, 2)).astype(np.float32))
    assert trunc.tolist() == [True, False]
    so, _ = single.reset(seed=5)
    np.testing.assert_allclose(vo[0], so, atol=1e-4)
    for _ in range(4):
        a = rng.uniform(0, 512, (2, 2)).astype(np.float32)
        vo, vr, _, _, _ = venv.step(a)
        so, sr, _, _, _ = single.step(a[0])
        np.testing.assert_allclose(vo[0], so, atol=1e-4)
        np.testing.assert_allclose(vr[0], sr, atol=1e-5)


def test_compiled_dream_env_steps_like_the_eager_one_with_one_compile_per_function(dream_checkpoint):
    """HCLSM-Dream-PushT(compile=...): the same pixels, agent positions and rewards as the eager env for more steps
    than the model's history window (12; the padded history and the sliding one both covered), the step compiled
    once (its history padded from the first step) and the pixels once (they read slots alone)."""
    from torch._dynamo.testing import CompileCounterWithBackend

    counter = CompileCounterWithBackend("aot_eager")
    eager = gym.make("HCLSM-Dream-PushT", checkpoint=dream_checkpoint, device="cpu")
    compiled = gym.make("HCLSM-Dream-PushT", checkpoint=dream_checkpoint, device="cpu", compile=counter)
    assert_steps_like(eager, compiled, HCLSMConfig.preset("tiny").history + 4)
    assert counter.frame_count == 2


def assert_steps_like(eager, other, steps: int) -> None:
    """Both envs, reset with one seed and stepped with the same random actions, give the same observations and
    rewards (pixels to within uint8 rounding)."""
    eager.reset(seed=3)
    other.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(steps):
        a = rng.uniform(0, 512, 2).astype(np.float32)
        (eo, er, *_), (oo, orew, *_) = eager.step(a), other.step(a)
        assert np.abs(eo["pixels"].astype(int) - oo["pixels"].astype(int)).max() <= 1
        np.testing.assert_allclose(oo["agent_pos"], eo["agent_pos"], atol=1e-3)
        assert orew == pytest.approx(er, abs=1e-5)


def test_aoti_dream_env_steps_like_the_eager_one_and_a_second_env_loads_its_packages(dream_checkpoint, tmp_path,
                                                                                     monkeypatch):
    """compile="aoti": the step and the pixel observation built by AOTInductor give the eager env's pixels, agent
    positions and rewards past the history window; a second env with the same weights and batch loads the cached
    packages (the files are not rebuilt), and a build that fails leaves no file in the cache. Built with frozen
    weights only: the autotuned micro-GEMMs of the shipped options took this test from about 1 to 2-4 minutes on
    the project's 2-core CPU (session 30; their outputs on the small model were within 4e-6 of the eager step)."""
    import os

    from hclsm import aoti

    monkeypatch.setattr(aoti, "AOTI_CONFIGS", {"freezing": True})
    cache = tmp_path / "aoti"
    eager = gym.make("HCLSM-Dream-PushT", checkpoint=dream_checkpoint, device="cpu")
    built = gym.make("HCLSM-Dream-PushT", checkpoint=dream_checkpoint, device="cpu", compile="aoti", aoti_cache=cache)
    assert_steps_like(eager, built, HCLSMConfig.preset("tiny").history + 4)
    files = sorted(cache.iterdir())
    assert [f.name.split("_")[0] for f in files] == ["pixels", "step"]
    stamps = [os.stat(f).st_mtime_ns for f in files]
    again = gym.make("HCLSM-Dream-PushT", checkpoint=dream_checkpoint, device="cpu", compile="aoti", aoti_cache=cache)
    again.reset(seed=3)
    assert np.isfinite(again.step(np.full(2, 256, np.float32))[1])
    assert sorted(cache.iterdir()) == files and [os.stat(f).st_mtime_ns for f in files] == stamps

    def broken(*args, **kwargs):
        raise RuntimeError("build failed")

    other = tmp_path / "broken"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(torch._inductor, "aoti_compile_and_package", broken)
        with pytest.raises(RuntimeError, match="build failed"):
            aoti.aoti_package(torch.nn.Linear(2, 2), (torch.zeros(1, 2),), other, "linear")
    assert list(other.iterdir()) == []


@pytest.mark.xdist_group("tiny_run")
@pytest.mark.xfail(strict=True, reason=(
    "known shortfall, measured 2026-12-13: CEM on CPU-trained tiny models ends farther from P1 goals than "
    "uniform random actions (checkpoints/hclsm_tiny_cpu.pt over 10 val20 pairs: 20.5 vs 12.5, "
    "scripts/evaluate_shipped.sh); still so on 2026-12-15 with 20 px moves per block and the observed-agent "
    "correction, and with session 11's 60 px moves. The shipped small model with that planner ends nearer than random (50 val20 pairs: 6.03 vs "
    "12.01, success 0.22 vs 0.14, README). strict: remove this marker once it passes."))
def test_mpc_on_a_tiny_trained_model_beats_random_on_p1_cost(tiny_run, tiny_dataset):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from agents.plan_pusht import ModelAgent, RandomAgent
    from hclsm.training.checkpoint import load_model

    _, res, _ = tiny_run
    model = load_model(res.run_dir / "model.pt")
    pairs = protocols.p1_pairs(PushTClips.open(tiny_dataset[0]), 4, seed=1)
    final = {}
    for name, agent in (("mpc", ModelAgent(model, CEM(PlannerConfig(samples=64, iterations=3, elites=8)), "p1",
                                           torch.device("cpu"))),
                        ("random", RandomAgent(0))):
        results = protocols.run_p1(agent, pairs)
        final[name] = float(np.mean([r.extra["final_distance"] for r in results]))
    assert final["mpc"] < final["random"], final


def test_goal_weights_and_relative_step_reach_the_planner_and_bad_ones_are_refused(dream_checkpoint):
    import argparse
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from agents.plan_pusht import ModelAgent, contact_px, goal_weights, step_px
    from hclsm.training.checkpoint import load_model

    assert goal_weights("1,0,0.5") == {"w_slots": 1.0, "w_agent": 0.0, "w_pose": 0.5}
    assert step_px("20") == 20.0 and step_px("none") is None
    assert contact_px("45") == 45.0 and contact_px("None") is None
    for bad in ("0", "-5", "inf", "x"):
        with pytest.raises(argparse.ArgumentTypeError, match="not a step in px > 0 or 'none'"):
            step_px(bad)
        with pytest.raises(argparse.ArgumentTypeError, match="not a distance in px > 0 or 'none', e.g. 45"):
            contact_px(bad)
    for bad in ("1,0", "1,x,0", "0,0,0", "1,-1,0", "1,nan,0"):
        with pytest.raises(argparse.ArgumentTypeError, match="three comma-separated weights"):
            goal_weights(bad)
    model = load_model(dream_checkpoint)
    agent = ModelAgent(model, CEM(PlannerConfig(samples=8, iterations=1, elites=2)), "p1", torch.device("cpu"),
                       goal_weights=goal_weights("0,0,1"))
    agent.reset(goal_image=np.full((96, 96, 3), 255, np.uint8))
    cost = agent._make_cost(None)
    assert (cost.w_slots, cost.w_agent, cost.w_pose) == (0.0, 0.0, 1.0)
    assert cost.agent_offset is None  # no observation yet: nothing to correct the agent head by
    assert agent.mpc.relative_step_px == 60.0  # the default: moves of at most 60 px per block
    absolute = ModelAgent(model, CEM(PlannerConfig(samples=8, iterations=1, elites=2)), "p2", torch.device("cpu"),
                          relative_step_px=step_px("none"))
    assert absolute.mpc.relative_step_px is None


def test_fine_step_plans_short_moves_once_the_block_is_near_the_goal(dream_checkpoint):
    """P2 with --fine-step 20,15: 60 px moves while the reader puts the block 30 px from the goal pose, 20 px
    moves at 10 px, back to 60 px when it is pushed away again; bad values are refused with the form."""
    import argparse
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from agents.plan_pusht import ModelAgent, fine_step
    from hclsm.geometry import GOAL_POSE
    from hclsm.training.checkpoint import load_model
    from hclsm.world_model.agent_dynamics import AgentDynamics

    assert fine_step("20,15") == (20.0, 15.0)
    for bad in ("20", "20,0", "x,5", "20,inf"):
        with pytest.raises(argparse.ArgumentTypeError, match="not PX,WITHIN_PX"):
            fine_step(bad)

    class Reader:  # puts the block where the test says
        pose = None

        def read(self, frames):
            return torch.zeros(1, 2), self.pose[None]

    model, reader = load_model(dream_checkpoint), Reader()
    agent = ModelAgent(model, CEM(PlannerConfig(samples=8, iterations=1, elites=2, horizon=2)), "p2",
                       torch.device("cpu"), reader=reader, agent_dynamics=AgentDynamics.load(None),
                       fine_step=(20.0, 15.0))
    obs = {"pixels": np.full((96, 96, 3), 255, np.uint8), "agent_pos": np.array([100.0, 100.0], np.float32)}
    seen = []
    for shift in (30.0, 10.0, 30.0):
        reader.pose = torch.tensor(GOAL_POSE, dtype=torch.float32) + torch.tensor([shift, 0.0, 0.0])
        agent.mpc.queue = []  # replan at this step
        agent.act(obs, None)
        seen.append(agent.mpc.relative_step_px)
    assert seen == [60.0, 20.0, 60.0]


def test_goal_cost_reads_the_agent_shifted_by_the_heads_error_on_the_observed_position(dream_checkpoint):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from agents.plan_pusht import ModelAgent
    from hclsm.training.checkpoint import load_model

    model = load_model(dream_checkpoint)
    obs = {"pixels": np.full((96, 96, 3), 255, np.uint8), "agent_pos": np.array([100.0, 200.0], np.float32)}
    costs = {}
    for correct in (True, False):
        agent = ModelAgent(model, CEM(PlannerConfig(samples=8, iterations=1, elites=2, horizon=2)), "p1",
                           torch.device("cpu"), correct_agent=correct)
        agent.reset(goal_image=np.full((96, 96, 3), 255, np.uint8))
        agent.act(obs, None)
        costs[correct] = agent._make_cost(agent.mpc.last_state)
    with torch.no_grad():
        head = model.agent_position(agent.mpc.last_state)[0]
    observed = torch.as_tensor(model.normalizer.normalize(obs["agent_pos"].astype(np.float64)), dtype=torch.float32)
    torch.testing.assert_close(costs[True].agent_offset, observed - head)
    assert costs[False].agent_offset is None
    # a state the head reads at `head` is costed as if it were at the observed position
    goal = costs[True].goal_agent
    traj = model.imagine(agent.mpc.last_state, torch.zeros(1, 1, 2))
    with torch.no_grad():
        read = model.agent_position(traj)[:, -1]
        c_on, c_off = costs[True](traj), costs[False](traj)
    w = costs[True].w_agent
    expected = w * (((read + observed - head - goal) ** 2).sum(-1) - ((read - goal) ** 2).sum(-1))
    torch.testing.assert_close(c_on - c_off, expected, rtol=1e-4, atol=1e-5)


def test_sb3_wrappers_scale_actions_and_observations():
    from hclsm.envs.wrappers import NormalizedAction, make_real_env

    env = make_real_env()
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs) and obs.shape == (18,)
    world = np.array([[0.0, 512.0], [256.0, 100.0]], np.float32)
    for w in world:
        np.testing.assert_allclose(env.action(NormalizedAction.to_agent(w)), w, atol=1e-3)
    with pytest.raises(ValueError, match="NaN"):
        env.action(np.array([np.nan, 0.0]))


@pytest.mark.parametrize("env_kind,algo", [("real", "ppo"), ("dream", "sac")])
def test_short_sb3_training_gives_a_policy_the_harness_runs(tmp_path, env_kind, algo, dream_checkpoint):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from agents.sb3_agent import SB3Agent
    from agents.train_sb3 import train

    # the CLI's progress bar (SB3 needs rich for it) on one of the two runs
    path = train(algo, env_kind, 64, tmp_path / "sb3", n_envs=2, checkpoint=str(dream_checkpoint),
                 progress=env_kind == "real")
    agent = SB3Agent(path)
    res = protocols.run_p2(agent, [1000], max_steps=5)
    assert res[0].steps == 5 and len(agent.latencies) == 5


def _graph_case(model, seed):
    """A start state for 16 candidates, a GoalCost and candidate actions on the model's device."""
    from hclsm.planners.costs import GoalCost

    device = next(model.parameters()).device
    g = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (1, 3, 3, 96, 96), generator=g, dtype=torch.uint8).to(device)
    with torch.no_grad():
        state = model.observe(frames, (torch.rand(1, 2, 2, generator=g) * 2 - 1).to(device))
        goal = model.observe(frames[:, -1:].flip(-1))
    cost = GoalCost(model, goal.slots[0], goal.alive[0], model.agent_position(goal)[0],
                    torch.tensor([256.0, 256.0, 0.5], device=device))
    rep = state.index(torch.zeros(16, dtype=torch.long, device=device))
    actions = (torch.rand(16, 10, 2, generator=g) * 2 - 1).to(device)
    return rep, cost, actions


def _tiny(device):
    torch.manual_seed(0)
    return HCLSM(HCLSMConfig.preset("tiny")).to(device).eval()


def test_graphed_rollout_cost_rejects_what_it_cannot_replay():
    from hclsm.planners.cuda_graph import GraphedRolloutCost

    model = _tiny("cpu")
    rep, cost, actions = _graph_case(model, 0)
    with pytest.raises(ValueError, match="CUDA"):
        GraphedRolloutCost(model)(rep, cost, actions)
    with pytest.raises(ValueError, match="needs a CUDA device"):
        from hclsm.planners.mpc import WorldModelMPC

        WorldModelMPC(model, CEM(PlannerConfig(samples=8, iterations=1, elites=2)), lambda s: cost, cuda_graph=True)
    with pytest.raises(ValueError, match="graph_plan records the search"):
        WorldModelMPC(model, CEM(PlannerConfig(samples=8, iterations=1, elites=2)), lambda s: cost, graph_plan=True)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU (run on the device machine)")
def test_graphed_rollout_cost_equals_eager_and_follows_new_inputs():
    from hclsm.planners.costs import TaskCost
    from hclsm.planners.cuda_graph import GraphedRolloutCost

    model = _tiny("cuda")
    graphed = GraphedRolloutCost(model)
    for seed in (0, 1):  # the second call reuses the recorded graph with a new state, goal and actions
        rep, cost, actions = _graph_case(model, seed)
        for c in (cost, TaskCost(model)):  # TaskCost keeps its default goal pose on the CPU
            with torch.no_grad():
                eager = c(model.rollout(rep, actions))
                replay = graphed(rep, c, actions)
            assert torch.allclose(replay, eager, rtol=1e-4, atol=1e-5), (replay - eager).abs().max()
    assert len(graphed.graphs) == 2 and None not in graphed.graphs.values()


def test_padded_history_and_compiled_step_give_the_same_rollout_with_one_compile():
    """A state padded to the model's window imagines what the unpadded one does, and its compiled
    step (here the "eager" backend: tracing without code generation) compiles once for the whole
    horizon; the unpadded history changes shape every step, so it would recompile every step."""
    from torch._dynamo.testing import CompileCounter

    model = _tiny("cpu")
    rep, cost, actions = _graph_case(model, 0)
    padded = rep.padded(model.cfg.history)
    assert padded.dyn.hist.shape[1] == model.cfg.history and not padded.dyn.valid()[:, 0].any()
    counter = CompileCounter()
    step = model.compiled_step(backend=counter)
    with torch.no_grad():
        eager = model.rollout(rep, actions)
        for traj in (model.rollout(padded, actions), model.rollout(padded, actions, step)):
            assert torch.allclose(traj.slots, eager.slots, atol=1e-5), (traj.slots - eager.slots).abs().max()
            assert torch.allclose(cost(traj), cost(eager), atol=1e-5)
    assert counter.frame_count == 1
    torch._dynamo.reset()


def test_mpc_with_compiled_step_plans_like_the_eager_one(monkeypatch):
    from hclsm.planners import mpc as mpc_module
    from hclsm.planners.costs import TaskCost

    monkeypatch.setattr(mpc_module, "COMPILE_BACKEND", "eager")
    model = _tiny("cpu")
    obs = {"pixels": np.full((96, 96, 3), 255, np.uint8), "agent_pos": np.array([100.0, 200.0], np.float32)}
    acts = []
    for compiled in (False, True):
        cfg = PlannerConfig(samples=16, iterations=2, elites=4, horizon=2, frameskip=2, seed=0)
        agent = mpc_module.WorldModelMPC(model, CEM(cfg), lambda state: TaskCost(model), compile_step=compiled)
        acts.append(agent.act(obs))
    np.testing.assert_allclose(acts[0], acts[1], atol=1e-3)
    torch._dynamo.reset()


def test_chain_blocks_moves_each_target_at_most_one_step_from_the_last():
    from hclsm.planners.mpc import chain_blocks

    deltas = torch.tensor([[[1.0, 1.0], [1.0, 1.0], [0.5, -1.0]]])
    out = chain_blocks(deltas, torch.tensor([0.0, 0.9]), torch.tensor([0.1, 0.2]))
    # each block moves delta * step from the last; y stops at the table's edge (1.0) and moves back from there
    np.testing.assert_allclose(out[0].numpy(), [[0.1, 1.0], [0.2, 1.0], [0.25, 0.8]], atol=1e-6)


def test_relative_mpc_executes_targets_within_the_step_of_the_last_action():
    from hclsm.planners.costs import TaskCost
    from hclsm.planners.mpc import WorldModelMPC

    model = _tiny("cpu")
    with pytest.raises(ValueError, match="relative_step_px must be > 0"):
        WorldModelMPC(model, CEM(PlannerConfig()), lambda s: TaskCost(model), relative_step_px=0.0)
    cfg = PlannerConfig(samples=16, iterations=2, elites=4, horizon=3, frameskip=2, init_std=1.0, seed=0)
    agent = WorldModelMPC(model, CEM(cfg), lambda state: TaskCost(model), relative_step_px=10.0)
    obs = {"pixels": np.full((96, 96, 3), 255, np.uint8), "agent_pos": np.array([100.0, 200.0], np.float32)}
    acts = [agent.act(obs)]
    acts += [agent.act(obs) for _ in range(5)]  # one block of 2 env steps per replan: 3 replans
    per_px = (np.asarray(model.normalizer.high) - np.asarray(model.normalizer.low)) / 512.0
    tol = 10.0 * per_px + 1e-3
    assert np.all(np.abs(acts[0] - obs["agent_pos"]) <= tol)  # first block: from the observed agent position
    blind = WorldModelMPC(model, CEM(cfg), lambda state: TaskCost(model), relative_step_px=10.0)
    first = blind.act({"pixels": obs["pixels"]})  # no agent_pos in the observation: from the agent head
    with torch.no_grad():
        head = model.normalizer.unnormalize(model.agent_position(blind.last_state)[0].clamp(-1, 1).double()).numpy()
    assert np.all(np.abs(first - head) <= tol) and np.abs(first - obs["agent_pos"]).max() > 10.0
    for b in (0, 2, 4):
        np.testing.assert_array_equal(acts[b], acts[b + 1])  # a block repeats its target
    for b in (2, 4):
        assert np.all(np.abs(acts[b] - acts[b - 1]) <= tol)  # later blocks: from the last executed action
    assert np.abs(np.stack(acts) - acts[0]).max() > 1.0  # and the plan does move


def test_mpc_does_not_imagine_for_a_cost_that_reads_the_actions_alone(monkeypatch):
    """A cost with reads_imagination False gets PlannedActions and the world model rolls nothing; the plan is
    the one the same cost gives on imagined trajectories (it reads only their actions)."""
    from hclsm.planners.costs import PlannedActions
    from hclsm.planners.mpc import WorldModelMPC

    model = _tiny("cpu")
    target = torch.tensor([0.3, -0.2])

    class ActionCost:  # the mean squared distance of the planned targets to `target`
        def __init__(self, reads):
            self.reads_imagination, self.seen = reads, []

        def __call__(self, traj):
            self.seen.append(type(traj))
            return ((traj.actions - target) ** 2).sum(-1).mean(-1)

    obs = {"pixels": np.full((96, 96, 3), 255, np.uint8), "agent_pos": np.array([100.0, 200.0], np.float32)}
    cfg = PlannerConfig(samples=16, iterations=2, elites=4, horizon=2, frameskip=2, seed=0)
    acts, costs = [], []
    for reads in (True, False):
        cost = ActionCost(reads)
        agent = WorldModelMPC(model, CEM(cfg), lambda state, c=cost: c, relative_step_px=20.0)
        calls = []
        rollout = model.rollout
        monkeypatch.setattr(model, "rollout", lambda *a, _c=calls, _r=rollout, **k: _c.append(1) or _r(*a, **k))
        acts.append(agent.act(obs))
        costs.append(cost)
        assert (len(calls) > 0) == reads  # imagined only for the cost that reads it
        monkeypatch.undo()
    assert set(costs[1].seen) == {PlannedActions} and PlannedActions not in costs[0].seen
    np.testing.assert_allclose(acts[0], acts[1], atol=1e-5)


def test_p2_replan_log_records_the_reading_beside_the_truth(dream_checkpoint, tmp_path):
    """One replan per 5-step block, each with the true and the read coverage; the shipped reader and refiner
    read the first frames of seed 1000 within a few px (the log's own numbers, not the planner's)."""
    from benchmarks import p2_replan_log

    rows = p2_replan_log.main(["--seeds", "1000", "--out", str(tmp_path), "--", "--checkpoint", str(dream_checkpoint),
                               "--max-steps", "10", "--samples", "2", "--iterations", "1", "--elites", "1"])
    assert [r["step"] for r in rows] == [0, 5] and all(r["seed"] == 1000 for r in rows)
    assert all(r["read_error_px"] < 5.0 and abs(r["read_coverage"] - r["true_coverage"]) < 0.1 for r in rows)
    assert (tmp_path / "replans.json").exists()


def test_p2_stall_probe_plays_every_scored_plan_from_the_exact_state(dream_checkpoint, tmp_path):
    """At the replan it is asked for, the probe scores CEM's plan and every push plan; the saved state and targets
    replay to the true coverage it reports, and each fit's prediction is a coverage."""
    from benchmarks import p2_stall_probe
    from hclsm.envs import pusht_sim
    from hclsm.planners.push_primitives import PushPrimitives

    rows = p2_stall_probe.main(["--seeds", "1000", "--steps", "3", "--out", str(tmp_path), "--", "--checkpoint",
                                str(dream_checkpoint), "--max-steps", "8", "--samples", "2", "--iterations", "1",
                                "--elites", "1"])
    assert len(rows) == 1 and rows[0]["step"] == 5  # the first replan at or after step 3
    r = rows[0]
    assert r["plans"] == 1 + len(PushPrimitives()) == len(r["agent_cost"]) == len(r["true_best_coverage"])
    pred = np.asarray(r["predicted_best_coverage"])
    assert pred.shape == (3, r["plans"]) and ((pred >= 0) & (pred <= 1)).all()  # the shipped ensemble's three fits
    env = pusht_sim.make_env(obs_type="state", max_episode_steps=None)
    env.reset(seed=0)
    for k in (0, r["chosen"]["index"], r["really_best"]["index"]):
        pusht_sim.restore(env, np.asarray(r["env_state"]))
        covs = [env.step(np.asarray(t, np.float32))[4]["coverage"] for t in np.repeat(r["targets_px"][k], 5, 0)]
        assert max(covs) == pytest.approx(r["true_best_coverage"][k], abs=1e-9)
    assert r["really_best"]["true_best_coverage"] == max(r["true_best_coverage"])
    with pytest.raises(SystemExit):
        p2_stall_probe.main(["--steps", "a,b", "--out", str(tmp_path)])


def test_p1_exported_pairs_round_trip_and_the_solved_by_step_plot(tiny_dataset, tmp_path):
    """export -> load_pairs gives back protocols.p1_pairs' pairs exactly; plot draws each run's solved-by-step curve
    from the step each pair first passed, and names a bad run argument."""
    import json

    from benchmarks.p1_exported_pairs import export, load_pairs, plot_solved

    npz = tmp_path / "pairs.npz"
    export(str(tiny_dataset[0]), str(npz), 4)
    want = protocols.p1_pairs(PushTClips.open(tiny_dataset[0]), 4, seed=0)
    got = load_pairs(str(npz), None)
    assert [(p.episode, p.start) for p in got] == [(p.episode, p.start) for p in want]
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g.goal_state, w.goal_state)
        np.testing.assert_array_equal(g.actions, w.actions)
    assert [(p.episode, p.start) for p in load_pairs(str(npz), 2, skip=1)] == [(p.episode, p.start) for p in want[1:3]]

    def run_file(name, steps):  # steps: the step each pair was solved at, None for a failure
        eps = [{"success": s is not None, "steps": 50 if s is None else s} for s in steps]
        (tmp_path / name).write_text(json.dumps({"episodes": eps}))
        return str(tmp_path / name)

    a, b = run_file("a.json", [3, None]), run_file("b.json", [10, 50])
    curves = plot_solved([f"two={a},{b}", f"one={a}"], str(tmp_path / "solved.png"))
    assert (tmp_path / "solved.png").stat().st_size > 0
    assert curves["two"][2] == 0.0 and curves["two"][3] == 0.25 and curves["two"][10] == 0.5 and curves["two"][50] == 0.75
    assert curves["one"][-1] == 0.5
    with pytest.raises(SystemExit, match="LABEL=FILE"):
        plot_solved([a], str(tmp_path / "x.png"))


def test_p1_state_ablation_reads_the_goal_and_the_present_as_the_simulator_has_them(tiny_dataset, dream_checkpoint,
                                                                                   tmp_path, capsys):
    """p2_state_ablation.py --true-reading --pairs: P1's goal image is read as the goal state itself (the cost's
    goal agent position and block pose are the pair's goal_state) and the run writes P1's results JSON."""
    import json

    from agents import plan_pusht
    from benchmarks.p1_exported_pairs import export
    from benchmarks.p2_state_ablation import main

    npz = tmp_path / "pairs.npz"
    export(str(tiny_dataset[0]), str(npz), 2)
    goals = []
    build = plan_pusht.build_agent

    def spy(args, device):  # the wrapped agent's goal reading after each reset
        agent, model = build(args, device)
        reset = agent.reset

        def watched_reset(**kw):
            reset(**kw)
            goals.append((kw["goal_state"], agent.goal_agent_px.numpy(), agent.goal_cost_args["goal_pose"].numpy()))

        agent.reset = watched_reset
        return agent, model

    plan_pusht.build_agent = spy
    try:
        main(["--true-reading", "--pairs", str(npz), "--first", "1", "--out", str(tmp_path / "abl.json"), "--",
              "--checkpoint", str(dream_checkpoint), "--samples", "4", "--iterations", "1", "--elites", "2"])
    finally:
        plan_pusht.build_agent = build
    (goal, agent_px, pose), = goals
    np.testing.assert_allclose(agent_px, goal[6:8], atol=1e-3)
    np.testing.assert_allclose(pose, goal[:3], atol=1e-4)
    assert json.loads((tmp_path / "abl.json").read_text())["summary"]["episodes"] == 1
    for bad, msg in ((["--pairs", str(npz), "--out", str(tmp_path / "folder")], "ending in .json"),
                     (["--pairs", str(tmp_path / "nope.npz"), "--out", str(tmp_path / "x.json")], "no such file")):
        with pytest.raises(SystemExit):
            main(["--true-reading", *bad])
        assert msg in capsys.readouterr().err
        assert not (tmp_path / "x.json").exists()


def test_p1_pair_trace_rows_are_the_true_errors_every_block(tiny_dataset, dream_checkpoint, tmp_path):
    """p1_pair_trace.py: a row every 5 env steps, the first one the pair's start state against its goal, as many
    rows as the steps played; bad indices name the file's range."""
    import json
    import math

    from agents import plan_pusht
    from benchmarks.p1_exported_pairs import export, load_pairs
    from benchmarks.p1_pair_trace import goal_errors, main, pose_errors
    from hclsm.envs import pusht_sim

    npz = tmp_path / "pairs.npz"
    export(str(tiny_dataset[0]), str(npz), 2)
    out = main(["--pairs", str(npz), "--indices", "1", "--out", str(tmp_path / "t.json"), "--",
                "--checkpoint", str(dream_checkpoint), "--samples", "4", "--iterations", "1", "--elites", "2",
                "--no-aoti-dynamics"])  # P1's CPU default would build an AOTInductor package first
    pair = load_pairs(str(npz), None)[1]
    env = pusht_sim.make_env(max_episode_steps=None)
    env.reset(seed=0)
    pusht_sim.restore_by_replay(env, pair.first_state, pair.actions)
    rows = out[1]["rows"]
    np.testing.assert_allclose(rows[0][1:], goal_errors(pusht_sim.get_state(env), pair.goal_state), atol=1e-6)
    assert [r[0] for r in rows] == list(range(0, out[1]["steps"], 5))
    assert json.loads((tmp_path / "t.json").read_text())["1"]["steps"] == out[1]["steps"]
    # the block pose each replan started from (the shipped reader's, here on the tiny model's agent), against the
    # simulator's: one row per cost made, every P1_EXECUTE_STEPS env steps (P1's replans); and the goal image's reading
    readings = out[1]["readings"]
    every = plan_pusht.P1_EXECUTE_STEPS
    assert readings and all(r[0] % every == 0 and r[1] >= 0 and 0 <= r[2] <= 180 for r in readings), readings
    assert len(out[1]["goal_reading"]) == 2
    assert pose_errors([0.0, 0.0, math.pi - 0.1], [3.0, 4.0, -math.pi + 0.1]) == pytest.approx((5.0, math.degrees(0.2)))
    with pytest.raises(SystemExit, match="pairs 0-1"):
        main(["--pairs", str(npz), "--indices", "2"])


def test_p1_replan_latency_times_each_replan_of_the_pairs_it_plays(tiny_dataset, dream_checkpoint, tmp_path):
    import json

    from benchmarks.p1_exported_pairs import export
    from benchmarks.p1_replan_latency import main

    npz = tmp_path / "pairs.npz"
    export(str(tiny_dataset[0]), str(npz), 3)
    out = tmp_path / "lat.json"
    res = main(["--pairs", str(npz), "--indices", "0,2", "--steps", "6", "--out", str(out), "--",
                "--checkpoint", str(dream_checkpoint), "--device", "cpu", "--samples", "4", "--iterations", "1",
                "--elites", "2", "--success-commit", "1", "--no-aoti-dynamics", "--execute-steps", "blocks"])
    assert res["replans"] == 2 * 2  # 6 steps of 5-step blocks: a replan at steps 0 and 5, per pair
    assert 0 < res["mean_s"] <= res["p95_s"] and json.loads(out.read_text())["replans"] == 4
    with pytest.raises(SystemExit, match="no such file"):
        main(["--pairs", str(tmp_path / "nope.npz")])
    with pytest.raises(SystemExit, match="must be >= 1"):
        main(["--pairs", str(npz), "--steps", "0"])
