"""P1's state cost (hclsm.planners.costs.p1_cost, GoalStateCost), its reach plan and its command line."""

import math

import numpy as np
import pytest
import torch

from hclsm.eval import protocols
from hclsm.geometry import tee_distance, to_block_frame
from hclsm.planners.costs import P1_ANGLE_RAD, P1_POS_PX, GoalStateCost, PlannedActions, p1_cost
from hclsm.planners.push_primitives import AGENT_RADIUS_PX, reach_plan


def test_p1_cost_is_the_protocols_distance_at_the_best_step_with_a_bonus_where_it_passes():
    assert (P1_POS_PX, P1_ANGLE_RAD) == (protocols.P1_POS_TOL, protocols.P1_ANGLE_TOL)
    pos = torch.tensor([[60.0, 30.0, 10.0, 40.0],  # passes at step 2, then drifts off
                        [60.0, 50.0, 40.0, 30.0],  # never passes, ends closest
                        [60.0, 15.0, 15.0, 15.0]])  # near enough in position, the angle never
    agent, block = 0.6 * pos, 0.8 * pos  # the 4-vector's norm is pos
    ang = torch.tensor([[0.3, 0.2, 0.1, 0.2], [0.3, 0.2, 0.1, 0.05], [0.5, 0.5, 0.5, 0.5]])
    got = p1_cost(agent, block, ang)
    step = pos / 20.0 + ang / (math.pi / 9)
    ok = (pos < 20.0) & (ang < math.pi / 9)
    want = (step - 10.0 * ok).min(1).values + 0.1 * (step - 10.0 * ok)[:, -1]
    torch.testing.assert_close(got, want)
    assert got[0] < -8 < got[1] and got.argsort().tolist() == [0, 1, 2]
    # each step's distance is the protocol's own (p1_distance) for states with those errors
    state, goal = np.zeros(10), np.zeros(10)
    state[0], state[2], state[6] = 8.0, 0.1, 6.0  # block 8 px and 0.1 rad off, agent 6 px
    one = float(p1_cost(torch.tensor([[6.0]]), torch.tensor([[8.0]]), torch.tensor([[0.1]])))
    assert math.isclose(one + 10.0 * 1.1, 1.1 * protocols.p1_distance(state, goal), rel_tol=1e-6)
    # a margin below 1 asks for more than the test: 15 px passes at 1, not at 0.5
    zero = torch.zeros(1, 4)
    assert p1_cost(agent[2:], block[2:], zero, 1.0) < -8 < p1_cost(agent[2:], block[2:], zero, 0.5)
    # agent_weight: the agent's error counts less outside the test, and the test itself is unchanged
    far_agent, placed = torch.tensor([[200.0, 200.0]]), torch.tensor([[5.0, 5.0]])
    assert float(p1_cost(far_agent, placed, zero[:, :2], agent_weight=0.25)) == pytest.approx(1.1 * math.hypot(50, 5) / 20)
    assert float(p1_cost(placed, placed, zero[:, :2], agent_weight=0.25)) < -8


def test_p1_cost_with_a_budget_scores_only_the_steps_the_budget_has_left():
    pos = torch.tensor([[60.0, 50.0, 40.0, 10.0],  # passes at its last step only
                        [60.0, 30.0, 30.0, 30.0]])  # never passes, closer within the first three steps
    agent, block, ang = 0.6 * pos, 0.8 * pos, torch.zeros(2, 4)
    full = p1_cost(agent, block, ang)
    assert full[0] < -8 < full[1]  # with every step counted, the late success wins
    step = pos / 20.0 - 10.0 * (pos < 20.0)
    for left, ranked in ((4, [0, 1]), (3, [1, 0]), (1, [0, 1])):
        got = p1_cost(agent, block, ang, steps_left=torch.tensor(left))
        want = step[:, :left].min(1).values + 0.1 * step[:, left - 1]
        torch.testing.assert_close(got, want)
        assert got.argsort().tolist() == ranked  # 3 steps left: the success after the budget no longer counts
    # more steps left than planned: as without a budget; none left (the episode's last step ran): the first counts
    torch.testing.assert_close(p1_cost(agent, block, ang, steps_left=torch.tensor(9)), full)
    torch.testing.assert_close(p1_cost(agent, block, ang, steps_left=torch.tensor(0)), 1.1 * step[:, 0])


def test_the_p1_agent_counts_its_steps_against_the_budget_in_its_cost(dream_checkpoint):
    """ModelAgent(budget=) hands GoalStateCost the steps left at each replan, from the episode's start."""
    from agents import plan_pusht
    from hclsm.envs import pusht_sim

    args = plan_pusht.make_parser().parse_args(
        ["--protocol", "p1", "--checkpoint", str(dream_checkpoint), "--samples", "4", "--iterations", "1",
         "--elites", "2", "--device", "cpu", "--execute-steps", "2", "--no-aoti-dynamics"])
    agent, _ = plan_pusht.build_agent(args, torch.device("cpu"))
    assert agent.budget == protocols.P1_BUDGET  # P1's default (--no-budget-cost: every planned step counts)
    assert plan_pusht.make_parser().parse_args(["--protocol", "p1", "--no-budget-cost"]).budget_cost is False
    seen, make = [], agent._make_cost

    def spy(state):
        cost = make(state)
        seen.append(cost.steps_left)
        return cost

    agent.mpc.make_cost = spy
    pair = protocols.P1Pair(0, 0, np.array([250.0, 250.0, 0.3, 0, 0, 0, 150.0, 150.0, 0, 0]), np.zeros((0, 2)),
                            np.array([260.0, 250.0, 0.3, 0, 0, 0, 200.0, 150.0, 0, 0]))
    env = pusht_sim.make_env(max_episode_steps=None)
    env.reset(seed=0)
    obs = protocols.start_p1_pair(env, pair, agent)
    for _ in range(5):
        obs = env.step(agent.act(obs, env))[0]
    assert [int(t) for t in seen if t is not None] == [50, 48, 46]  # a replan every 2 steps
    agent.reset()
    assert agent.steps == 0


def test_goal_state_cost_scores_the_paths_it_rolls_and_an_ensemble_by_its_worst_member(dream_checkpoint,
                                                                                         two_block_fits):
    from hclsm.training.checkpoint import load_model
    from hclsm.world_model.block_dynamics import BlockPath, EnsemblePath

    model = load_model(dream_checkpoint)
    n = model.normalizer
    members = two_block_fits
    now, p = torch.tensor([250.0, 240.0, 0.6]), n.unnormalize(torch.tensor([0.0, -0.1]))
    actions = torch.tensor([[[0.0, -0.1]] * 4, [[0.05, 0.0]] * 4, [[-0.1, -0.05]] * 4])
    path = lambda a: a  # noqa: E731  (the agent is at its target)
    goal_agent, goal_pose = torch.tensor([260.0, 230.0]), torch.tensor([255.0, 250.0, 0.5])
    with torch.no_grad():
        alone = []
        for m in members:
            cost = GoalStateCost(model, goal_agent, goal_pose, path, BlockPath(m, now, p, p))
            assert cost.reads_imagination is False
            alone.append(cost(PlannedActions(actions)))
            # by hand: P1's errors of the agent path and the rolled block poses, step by step
            agent = n.unnormalize(actions)
            pose = m.rollout(now, p, p, agent, agent)
            a_err, b_err = (agent - goal_agent).norm(dim=-1), (pose[..., :2] - goal_pose[:2]).norm(dim=-1)
            ang = (pose[..., 2] - goal_pose[2] + math.pi).remainder(2 * math.pi).sub(math.pi).abs()
            torch.testing.assert_close(alone[-1], p1_cost(a_err, b_err, ang))
        assert not torch.allclose(alone[0], alone[1])
        both = GoalStateCost(model, goal_agent, goal_pose, path, EnsemblePath(tuple(members), now, p, p))
        torch.testing.assert_close(both(PlannedActions(actions)), torch.maximum(*alone))
    with pytest.raises(ValueError, match="ensemble must be one of"):
        GoalStateCost(model, goal_agent, goal_pose, path, both.block_path, ensemble="best")
    with pytest.raises(ValueError, match="success_margin must be in"):
        GoalStateCost(model, goal_agent, goal_pose, path, both.block_path, success_margin=0.0)
    with pytest.raises(ValueError, match="agent_weight must be in"):
        GoalStateCost(model, goal_agent, goal_pose, path, both.block_path, agent_weight=1.5)


def _state_cost(model, members, shift: float = 0.0, **kw):
    """A GoalStateCost with an ensemble's block path, its present moved by `shift` px, on the model's device."""
    from hclsm.world_model.agent_dynamics import AgentDynamics, AgentPath
    from hclsm.world_model.block_dynamics import EnsemblePath

    dev = next(model.parameters()).device
    now = torch.tensor([250.0 + shift, 240.0, 0.6], device=dev)
    p = torch.tensor([200.0 + shift, 235.0], device=dev)
    path = AgentPath(AgentDynamics((0.7, 0.0, 0.3, 0.0, 0.0)), model.normalizer, p, p, p)
    goal_agent, goal_pose = torch.tensor([260.0, 230.0], device=dev), torch.tensor([255.0, 250.0, 0.5], device=dev)
    return GoalStateCost(model, goal_agent, goal_pose, path, EnsemblePath(tuple(members), now, p, p), now, **kw)


def test_graphs_of_costs_that_differ_in_settings_or_fits_are_kept_apart(dream_checkpoint, two_block_fits):
    """A CUDA graph bakes in a cost's plain values and the modules it calls (hclsm.planners.cuda_graph._settings): a
    graph recorded with one success margin or fit must not replay for another. The present is a tensor, swapped in."""
    from hclsm.planners.cuda_graph import _settings
    from hclsm.training.checkpoint import load_model

    model = load_model(dream_checkpoint)
    base = _settings(_state_cost(model, two_block_fits))
    assert _settings(_state_cost(model, two_block_fits, shift=30.0)) == base
    assert _settings(_state_cost(model, two_block_fits, success_margin=0.5)) != base
    assert _settings(_state_cost(model, two_block_fits[::-1])) != base


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU (run on the device machine)")
def test_a_graphed_state_cost_with_compiled_dynamics_equals_the_eager_one(dream_checkpoint, two_block_fits):
    """P1's planner on a GPU: GoalStateCost replayed as a CUDA graph (WorldModelMPC's default there) around the
    torch.compile'd block dynamics (plan_pusht's default there) scores what the eager cost does, follows each call's
    present, and records one graph per batch size."""
    import copy

    from hclsm.planners.cuda_graph import GraphedRolloutCost
    from hclsm.training.checkpoint import load_model

    model = load_model(dream_checkpoint, device="cuda")
    eager_fits = [copy.deepcopy(m).cuda() for m in two_block_fits]
    fits = [copy.deepcopy(m).cuda().compile_step() for m in two_block_fits]
    graphed = GraphedRolloutCost(model)
    g = torch.Generator(device="cuda").manual_seed(0)
    for K, shift in ((64, 0.0), (64, 30.0), (1, 10.0)):
        actions = torch.rand(K, 25, 2, generator=g, device="cuda") * 0.6 - 0.3
        with torch.no_grad():
            want = _state_cost(model, eager_fits, shift)(PlannedActions(actions))
            got = graphed(None, _state_cost(model, fits, shift), actions)
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-3)
    assert len(graphed.graphs) == 2 and None not in graphed.graphs.values()
    # the same cost object again (as CEM's iterations pass it) with its present moved in place: copied again
    costs = _state_cost(model, fits), _state_cost(model, eager_fits)
    with torch.no_grad():
        before = graphed(None, costs[0], actions)
        for c in costs:
            c.block_now.add_(15.0)  # the block path's present too: one tensor
        got, want = graphed(None, costs[0], actions), costs[1](PlannedActions(actions))
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-3)
    assert not torch.allclose(got, before)
    # P1's budget (--budget-cost): the steps left are a tensor too, copied in at each replay like the present
    actions = torch.rand(64, 25, 2, generator=g, device="cuda") * 0.6 - 0.3
    scores = []
    for left in (25, 4, 1):
        costs = [_state_cost(model, f, steps_left=torch.tensor(left, device="cuda")) for f in (fits, eager_fits)]
        with torch.no_grad():
            got, want = graphed(None, costs[0], actions), costs[1](PlannedActions(actions))
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-3)
        scores.append(got)
    assert not torch.allclose(scores[0], scores[1]) and not torch.allclose(scores[1], scores[2])


def test_the_search_a_graph_records_is_cems_search_on_relative_targets(dream_checkpoint, two_block_fits):
    """What GraphedPlan records (its _search, run eagerly here on the CPU): CEM.iterate over the candidates mapped by
    chain_blocks from the anchor, scored on the actions alone; the same as WorldModelMPC's per-iteration search."""
    from hclsm.planners.cem import CEM, PlannerConfig, chain_blocks
    from hclsm.planners.cuda_graph import GraphedPlan
    from hclsm.training.checkpoint import load_model

    model = load_model(dream_checkpoint)
    planner = CEM(PlannerConfig(samples=32, iterations=3, elites=4, horizon=5))
    cost = _state_cost(model, two_block_fits)
    anchor, step, mean = torch.tensor([0.1, -0.2]), torch.tensor([0.08, 0.08]), torch.zeros(5, 2)
    noise = planner.noise((5, 2))
    with torch.no_grad():
        got = GraphedPlan(model, planner)._search(None, cost, mean, noise, anchor, step)
        want = planner.iterate(lambda a: cost(PlannedActions(chain_blocks(a[:, ::5], anchor, step)
                                                             .repeat_interleave(5, 1))), mean, noise)
        absolute = GraphedPlan(model, planner)._search(None, cost, mean, noise, None, None)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w)
    assert not torch.equal(absolute[0], got[0])  # the anchor and step were used


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU (run on the device machine)")
def test_a_graphed_search_plans_what_the_eager_search_does_with_the_same_noise(dream_checkpoint, two_block_fits):
    """GraphedPlan (--graph-plan): CEM's whole search with relative targets as one CUDA graph returns the plan, final
    mean and best cost of CEM.iterate on the same draws, and follows each replan's present and warm start."""
    import copy

    from hclsm.planners.cem import CEM, PlannerConfig, chain_blocks
    from hclsm.planners.cuda_graph import GraphedPlan, evaluate
    from hclsm.training.checkpoint import load_model

    model = load_model(dream_checkpoint, device="cuda")
    fits = [copy.deepcopy(m).cuda().compile_step() for m in two_block_fits]
    planner = CEM(PlannerConfig(samples=64, iterations=4, elites=8, horizon=5), device="cuda")
    graphed = GraphedPlan(model, planner)
    anchor, step = torch.tensor([0.1, -0.2], device="cuda"), torch.tensor([0.08, 0.08], device="cuda")
    for k, (shift, mean) in enumerate(((0.0, torch.zeros(5, 2)), (30.0, torch.full((5, 2), 0.3)))):
        cost, mean = _state_cost(model, fits, shift), mean.cuda()
        planner.gen.manual_seed(k)
        noise = planner.noise((5, 2))

        def rollout_cost(actions, cost=cost):
            return evaluate(model, None, cost, chain_blocks(actions[:, ::5], anchor, step).repeat_interleave(5, 1))

        with torch.no_grad():
            want = planner.iterate(rollout_cost, mean, noise)
        planner.gen.manual_seed(k)
        got = graphed(None, cost, mean, anchor, step)
        torch.testing.assert_close(got, want[0])
        torch.testing.assert_close(planner.mean, want[2])
        assert planner.last_cost == pytest.approx(float(want[1]), rel=1e-5)
    assert len(graphed.graphs) == 1 and None not in graphed.graphs.values()


def test_reach_plan_walks_straight_when_the_way_is_clear_and_round_the_tee_when_not():
    block = torch.tensor([256.0, 256.0, 0.0], dtype=torch.float64)
    target = torch.tensor([256.0, 150.0], dtype=torch.float64)  # above the bar
    clear = reach_plan(block, target, 5, torch.tensor([100.0, 150.0], dtype=torch.float64))
    assert clear.shape == (1, 5, 2) and torch.allclose(clear[0], target.expand(5, 2))
    agent = torch.tensor([256.0, 420.0], dtype=torch.float64)  # below the stem: the straight way crosses the T
    plan = reach_plan(block, target, 5, agent)[0]
    assert torch.allclose(plan[-1], target) and not torch.allclose(plan[0], target)
    pts = torch.cat([agent[None], plan])
    f = torch.linspace(0, 1, 32, dtype=pts.dtype)[None, :, None]
    legs = pts[:-1, None] + f * (pts[1:, None] - pts[:-1, None])
    assert float(tee_distance(to_block_frame(block, legs.reshape(-1, 2))).amin()) >= AGENT_RADIUS_PX


def test_p1_state_cost_options_build_its_agent_and_bad_values_are_refused(dream_checkpoint):
    import argparse

    from agents import plan_pusht

    def agent(*extra):
        args = plan_pusht.make_parser().parse_args(["--checkpoint", str(dream_checkpoint), "--device", "cpu",
                                                    "--protocol", "p1", *extra])
        return plan_pusht.build_agent(args, torch.device("cpu"))[0]

    state = agent("--goal-cost", "state", "--goal-margin", "0.8", "--ensemble", "median", "--goal-agent-weight", "0.5")
    assert state.goal_cost == "state"
    assert state.goal_state_cost == {"success_margin": 0.8, "agent_weight": 0.5, "ensemble": "median"}
    assert isinstance(state.block_dynamics, tuple) and len(state.block_dynamics) == 3  # the shipped ensemble
    assert state.push_primitives is not None and state.mpc.proposals is not None
    assert state.push_primitives.depths_px == (3.0, 8.0, 20.0)
    assert agent("--goal-cost", "state", "--push-depths", "3,40").push_primitives.depths_px == (3.0, 40.0)
    assert agent("--goal-cost", "state", "--no-push-primitives").push_primitives is None
    default = agent()  # the state cost, its agent weight GOAL_AGENT_WEIGHT, the ensemble and push plans
    assert default.goal_cost == "state" and default.goal_state_cost["agent_weight"] == plan_pusht.GOAL_AGENT_WEIGHT
    assert isinstance(default.block_dynamics, tuple) and default.push_primitives is not None
    assert default.mpc.verify_commit and not agent("--no-verify-commit").mpc.verify_commit  # P1's default: on
    assert default.mpc.execute_steps == plan_pusht.P1_EXECUTE_STEPS == 2  # P1 replans every 2 env steps
    assert agent("--execute-steps", "blocks").mpc.execute_steps is None
    assert agent("--execute-steps", "3").mpc.execute_steps == 3
    slots = agent("--goal-cost", "slots")
    assert slots.goal_cost == "slots" and slots.push_primitives is None and not isinstance(slots.block_dynamics, tuple)
    assert agent("--reader", "none").goal_cost == "slots"  # the default falls back where its parts are off
    with pytest.raises(SystemExit, match="--goal-cost state reads the goal image with the state reader"):
        agent("--goal-cost", "state", "--block-dynamics", "none")
    for bad in ("0", "2.5", "x"):
        with pytest.raises(argparse.ArgumentTypeError, match="fraction of P1's tolerances"):
            plan_pusht.goal_margin(bad)
    for bad in ("3,0", "3,x", "inf"):
        with pytest.raises(argparse.ArgumentTypeError, match="push depth in px > 0"):
            plan_pusht.push_depths(bad)
    for bad in ("-0.1", "1.5", "x"):
        with pytest.raises(argparse.ArgumentTypeError, match=r"weight in \[0, 1\]"):
            plan_pusht.agent_weight(bad)


def test_the_state_cost_agent_plans_a_p1_pair_with_push_and_reach_plans(dream_checkpoint, tiny_dataset):
    """One P1 pair in the simulator: every replan scores the reach plan and the push plans beside CEM's, on the
    agent and block dynamics alone (no imagining), and the episode's result carries P1's distances."""
    from agents import plan_pusht
    from hclsm.data.clips import PushTClips

    args = plan_pusht.make_parser().parse_args(["--checkpoint", str(dream_checkpoint), "--device", "cpu",
                                                "--protocol", "p1", "--goal-cost", "state", "--samples", "8",
                                                "--iterations", "1", "--elites", "2", "--no-aoti-dynamics"])
    agent = plan_pusht.build_agent(args, torch.device("cpu"))[0]
    scored = []
    make_cost = agent.mpc.make_cost

    def spy(state):
        cost = make_cost(state)
        scored.append((type(cost).__name__, agent._push_plans(cost).shape))
        return cost

    agent.mpc.make_cost = spy
    pair = protocols.p1_pairs(PushTClips.open(tiny_dataset[0]), 1, seed=0)
    res = protocols.run_p1(agent, pair)[0]
    assert res.steps == 50 or res.success
    assert scored and all(name == "GoalStateCost" for name, _ in scored)
    assert all(shape[0] == len(agent.push_primitives) + 1 and shape[1:] == (5, 2) for _, shape in scored)
    assert np.isfinite(res.extra["final_distance"]) and agent.latencies
