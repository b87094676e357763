"""Push primitives (hclsm.planners.push_primitives), the MPC's proposals, and the block dynamics ensemble."""

import math

import numpy as np
import pytest
import torch

from hclsm.geometry import tee_distance, to_block_frame
from hclsm.planners.push_primitives import AGENT_RADIUS_PX, PushPrimitives, outline_contacts


def test_contacts_lie_on_the_outline_with_outward_normals():
    pts, nrm = outline_contacts(15.0)
    assert len(pts) == 32  # 480 px of outline every 15 px
    d = tee_distance(torch.as_tensor(pts)).numpy()
    np.testing.assert_allclose(d, 0.0, atol=1e-9)  # on the T's boundary
    out = tee_distance(torch.as_tensor(pts + 2.0 * nrm)).numpy()
    np.testing.assert_allclose(out, 2.0, atol=1e-9)  # 2 px along the normal is 2 px outside


def test_push_plans_approach_from_outside_and_end_pressed_into_the_tee():
    prims = PushPrimitives()
    block = torch.tensor([230.0, 280.0, 0.9], dtype=torch.float64)
    plans = prims.plans(block, horizon=5)
    assert plans.shape == (len(prims), 5, 2) and 0 < len(prims) <= 32 * 3 * 3
    d = tee_distance(to_block_frame(block, plans.reshape(-1, 2))).reshape(plans.shape[:2])
    assert (d[:, :2] >= AGENT_RADIUS_PX - 1e-6).all()  # approach and standoff: the agent's disc clear of the T
    assert (d[:, 2:] < AGENT_RADIUS_PX).all()  # the push: the disc overlaps where the T was
    assert (plans[:, 2:] == plans[:, 2:3]).all()  # later blocks hold the push target
    with pytest.raises(ValueError, match="horizon of >= 3"):
        prims.plans(block, horizon=2)
    with pytest.raises(ValueError, match="depths must be > 0"):
        PushPrimitives(depths_px=(0.0,))


def test_detours_walk_round_the_tee_and_leave_clear_plans_alone():
    """An agent below the stem: plans that start on the bar's far side walk round the T on waypoints whose
    straight legs keep the agent's disc off it, then run their own blocks; plans with a clear way are unchanged."""
    from hclsm.planners.push_primitives import detours

    prims = PushPrimitives()
    local = torch.as_tensor(prims._local(8))
    agent = torch.tensor([0.0, 160.0], dtype=torch.float64)  # 40 px below the stem's end
    out = detours(local, agent)

    def legs(plan):  # the straight walks agent -> block 0 -> block 1 -> ...
        pts = torch.cat([agent[None], plan])
        f = torch.linspace(0, 1, 32, dtype=pts.dtype)[None, :, None]
        return pts[:-1, None] + f * (pts[1:, None] - pts[:-1, None])  # (H, 32, 2)

    changed = [i for i in range(len(local)) if not torch.equal(out[i], local[i])]
    assert 0 < len(changed) < len(local)
    for i in range(len(local)):
        first = legs(out[i])[0]
        if i in changed:
            n = int((out[i, :, None] != local[i, None]).any(-1).all(-1).sum())  # blocks that are waypoints
            assert 1 <= n <= 3 and torch.equal(out[i, n:], local[i, : 8 - n])
            walk = legs(out[i])[: n + 1]  # to each waypoint, then to the approach point
            assert float(tee_distance(walk).amin()) >= AGENT_RADIUS_PX, i
        else:
            assert float(tee_distance(first).amin()) >= AGENT_RADIUS_PX  # the straight way was clear
    bar_top = [i for i in range(len(local)) if local[i, 0, 1] < -20]  # approaches from above the bar
    assert bar_top and all(i in changed for i in bar_top)


def test_a_push_plan_moves_the_block_in_the_simulator():
    """The plan to the middle of the bar's underside, straight in, 20 px deep, pushes the T along the bar's
    inward normal when gym_pusht plays it (5 env steps per block)."""
    from hclsm.envs import pusht_sim

    env = pusht_sim.make_env(obs_type="state", max_episode_steps=None)
    env.reset(seed=0)
    block = np.array([250.0, 250.0, 0.4])
    state = np.zeros(10)
    state[:3], state[6:8] = block, (420.0, 420.0)
    pusht_sim.restore(env, state)
    prims = PushPrimitives(depths_px=(20.0,), angles_deg=(0.0,))
    plans = prims.plans(torch.tensor(block), horizon=5).numpy()
    local = to_block_frame(torch.tensor(block), torch.as_tensor(plans[:, 1])).numpy()  # standoffs, block frame
    i = int(np.argmin(np.linalg.norm(local - [0.0, -17.0], axis=1)))  # below the bar's middle
    for target in plans[i]:
        for _ in range(5):
            env.step(target.astype(np.float32))
    moved = pusht_sim.get_state(env)[:3] - block
    inward = np.array([-math.sin(block[2]), math.cos(block[2])])  # the block frame's +y in the world
    assert moved[:2] @ inward > 5.0, moved


class ActionCost:
    """A cost on the planned actions alone: the mean squared distance of the executed targets to `target`."""

    reads_imagination = False

    def __init__(self, target: torch.Tensor):
        self.target = target

    def __call__(self, traj):
        return ((traj.actions - self.target) ** 2).sum(-1).mean(-1)


def test_mpc_executes_a_proposal_only_when_it_scores_lower():
    from hclsm.planners import CEM, PlannerConfig
    from hclsm.planners.mpc import WorldModelMPC
    from tests.test_planning import _tiny

    model = _tiny("cpu")
    target = torch.tensor([0.6, -0.5])

    obs = {"pixels": np.full((96, 96, 3), 255, np.uint8), "agent_pos": np.array([100.0, 200.0], np.float32)}
    cfg = PlannerConfig(samples=8, iterations=1, elites=2, horizon=3, frameskip=2, seed=0)
    good = target.expand(1, 3, 2).clone()
    bad = -good
    for proposal, wins in ((torch.cat([bad, good]), 1), (bad, 0)):
        agent = WorldModelMPC(model, CEM(cfg), lambda s: ActionCost(target), relative_step_px=10.0,
                              proposals=lambda cost, p=proposal: p)
        act = agent.act(obs)
        assert agent.proposal_wins == wins
        chosen = model.normalizer.normalize(act.astype(np.float64))
        assert (np.abs(chosen - target.numpy()).max() < 1e-5) == bool(wins)


def test_search_cost_scores_cems_candidates_and_the_full_cost_the_final_choice():
    """WorldModelMPC(search_cost=): CEM's iterations call the search cost only; the plan executed is the best of
    CEM's and the proposals under the full cost, which here prefers the proposal the search cost would not."""
    from hclsm.planners import CEM, PlannerConfig
    from hclsm.planners.mpc import WorldModelMPC
    from tests.test_planning import _tiny

    model = _tiny("cpu")
    full_target, search_target = torch.tensor([0.6, -0.5]), torch.tensor([-0.6, 0.5])
    calls = {"search": 0, "full": 0}

    class Counted(ActionCost):
        def __init__(self, target, name):
            super().__init__(target)
            self.name = name

        def __call__(self, traj):
            calls[self.name] += len(traj.actions)
            return super().__call__(traj)

    obs = {"pixels": np.full((96, 96, 3), 255, np.uint8), "agent_pos": np.array([100.0, 200.0], np.float32)}
    cfg = PlannerConfig(samples=8, iterations=2, elites=2, horizon=3, frameskip=2, seed=0)
    proposal = torch.cat([full_target.expand(1, 3, 2), search_target.expand(1, 3, 2)])
    agent = WorldModelMPC(model, CEM(cfg), lambda s: Counted(full_target, "full"), relative_step_px=10.0,
                          proposals=lambda cost: proposal, search_cost=lambda cost: Counted(search_target, "search"))
    act = agent.act(obs)
    assert calls == {"search": 8 * 2, "full": 1 + 2}  # CEM's samples x iterations; its plan + the two proposals
    np.testing.assert_allclose(model.normalizer.normalize(act.astype(np.float64)), full_target.numpy(), atol=1e-5)


def test_one_fit_cuts_an_ensemble_cost_to_its_first_fit(dream_checkpoint, two_block_fits):
    from agents import plan_pusht
    from hclsm.planners.costs import PlannedActions, TaskCost
    from hclsm.training.checkpoint import load_model
    from hclsm.world_model.block_dynamics import BlockPath, EnsemblePath

    model = load_model(dream_checkpoint)
    now, p = torch.tensor([250.0, 240.0, 0.6]), model.normalizer.unnormalize(torch.tensor([0.0, -0.1]))
    path = lambda a: a  # noqa: E731
    cost = TaskCost(model, agent_path=path, block_path=EnsemblePath(tuple(two_block_fits), now, p, p))
    one = plan_pusht.ModelAgent._one_fit(cost)
    assert isinstance(one.block_path, BlockPath) and one.block_path.dynamics is two_block_fits[0]
    actions = torch.tensor([[[0.0, -0.1]] * 4, [[0.05, 0.0]] * 4])
    alone = TaskCost(model, agent_path=path, block_path=BlockPath(two_block_fits[0], now, p, p))
    torch.testing.assert_close(one(PlannedActions(actions)), alone(PlannedActions(actions)))
    assert plan_pusht.ModelAgent._one_fit(alone) is alone

    def agent(*extra):
        args = plan_pusht.make_parser().parse_args(["--checkpoint", str(dream_checkpoint), "--device", "cpu", *extra])
        return plan_pusht.build_agent(args, torch.device("cpu"))[0]

    assert agent().mpc.search_cost is not None  # the default in P2 (since session 19) and P1
    assert agent("--no-search-one-fit").mpc.search_cost is None  # the ensemble throughout
    assert agent("--protocol", "p1").mpc.search_cost is not None
    assert agent("--protocol", "p1", "--no-search-one-fit").mpc.search_cost is None


def test_a_winning_proposal_runs_proposal_blocks_before_the_next_replan():
    """proposal_blocks=3: a proposal that wins is executed for 3 blocks (its approach, standoff and first push),
    CEM's plan for execute_blocks (1); the next replan comes after them, its warm start shifted by as many."""
    from hclsm.planners import CEM, PlannerConfig
    from hclsm.planners.mpc import WorldModelMPC
    from tests.test_planning import _tiny

    model = _tiny("cpu")
    target = torch.tensor([0.6, -0.5])

    obs = {"pixels": np.full((96, 96, 3), 255, np.uint8), "agent_pos": np.array([100.0, 200.0], np.float32)}
    cfg = PlannerConfig(samples=8, iterations=1, elites=2, horizon=4, frameskip=2, seed=0)
    good = torch.stack([torch.tensor([0.1 * h, -0.1 * h]) + target for h in range(4)])[None]
    for proposal, steps in ((good, 3 * 2), (-good, 1 * 2)):
        agent = WorldModelMPC(model, CEM(cfg), lambda s: ActionCost(target), relative_step_px=10.0,
                              proposals=lambda cost, p=proposal: p, proposal_blocks=3)
        agent.act(obs)
        assert len(agent.latencies) == 1 and len(agent.queue) == steps - 1
        assert agent.last_run == steps // 2
    with pytest.raises(ValueError, match="proposal_blocks"):
        WorldModelMPC(model, CEM(cfg), lambda s: ActionCost(target), proposal_blocks=0)


def test_a_plan_predicted_to_succeed_runs_success_blocks_before_the_next_replan():
    """success_blocks=4: a plan scored below SUCCESS_COST (every fit puts it past 0.95) runs 4 blocks, whether CEM's
    or a proposal; one scored above it runs execute_blocks (1)."""
    from hclsm.planners import CEM, PlannerConfig
    from hclsm.planners.mpc import SUCCESS_COST, WorldModelMPC
    from tests.test_planning import _tiny

    class Shifted(ActionCost):  # ActionCost + shift: below SUCCESS_COST for every plan when shift is -20
        def __init__(self, target, shift):
            super().__init__(target)
            self.shift = shift

        def __call__(self, traj):
            return super().__call__(traj) + self.shift

    model = _tiny("cpu")
    target = torch.tensor([0.6, -0.5])
    obs = {"pixels": np.full((96, 96, 3), 255, np.uint8), "agent_pos": np.array([100.0, 200.0], np.float32)}
    cfg = PlannerConfig(samples=8, iterations=1, elites=2, horizon=5, frameskip=2, seed=0)
    good = target.expand(1, 5, 2).clone()
    for proposal, shift, blocks in ((good, -20.0, 4), (-good, -20.0, 4), (good, 0.0, 1)):
        agent = WorldModelMPC(model, CEM(cfg), lambda s, d=shift: Shifted(target, d), relative_step_px=10.0,
                              proposals=lambda cost, p=proposal: p, success_blocks=4)
        agent.act(obs)
        assert agent.last_run == blocks and len(agent.queue) == blocks * 2 - 1
    assert -20.0 < SUCCESS_COST < -2.5
    with pytest.raises(ValueError, match="success_blocks"):
        WorldModelMPC(model, CEM(cfg), lambda s: ActionCost(target), success_blocks=0)


def test_verify_commit_replans_as_soon_as_the_rest_of_a_commitment_no_longer_passes():
    """verify_commit: at each block boundary of a success_blocks commitment the rest of the plan is scored from the
    new observation; while it passes the commitment runs on (3 checks in 4 blocks, one replan), and the first check
    that fails replans at once, its warm start shifted by the one block that ran."""
    from hclsm.planners import CEM, PlannerConfig
    from hclsm.planners.mpc import WorldModelMPC
    from tests.test_planning import _tiny

    model = _tiny("cpu")
    target = torch.tensor([0.6, -0.5])
    obs = {"pixels": np.full((96, 96, 3), 255, np.uint8), "agent_pos": np.array([100.0, 200.0], np.float32)}
    cfg = PlannerConfig(samples=8, iterations=1, elites=2, horizon=5, frameskip=2, seed=0)
    for passes in (True, False):
        shift = [-20.0]  # the costs made from now on: below SUCCESS_COST (a predicted success) or not

        def make_cost(state, shift=shift):
            cost = ActionCost(target)
            return lambda traj: cost(traj) + shift[0]

        agent = WorldModelMPC(model, CEM(cfg), make_cost, relative_step_px=10.0,
                              proposals=lambda cost: target.expand(1, 5, 2).clone(), success_blocks=4,
                              verify_commit=True)
        agent.act(obs)
        assert agent.committed and len(agent.queue) == 7
        shift[0] = -20.0 if passes else 0.0
        for _ in range(7 if passes else 2):
            agent.act(obs)
        if passes:
            assert (agent.commit_checks, agent.commit_aborts, len(agent.latencies), len(agent.queue)) == (3, 0, 1, 0)
        else:  # the check at the first boundary failed: a replan (no commitment now: one block) in the same act
            assert (agent.commit_checks, agent.commit_aborts, len(agent.latencies)) == (1, 1, 2)
            assert not agent.committed and agent.last_run == 1 and len(agent.queue) == 1
        assert len(agent.check_latencies) == agent.commit_checks
    with pytest.raises(ValueError, match="verify_commit"):
        WorldModelMPC(model, CEM(cfg), lambda s: ActionCost(target), verify_commit=True)


def test_execute_steps_replans_within_a_block_and_checks_commitments_every_few_steps():
    """execute_steps=3 with blocks of 2 steps: a plan predicted to fail runs its first block (2 steps; at most 3) and
    the next warm start drops that block; a commitment runs whole, checked after every 3 steps on the steps it has
    left (the 5 of its 8 that have not run), and the first check that fails replans at once with the 2 blocks it
    began dropped. Fewer than 1 step is refused."""
    from hclsm.planners import CEM, PlannerConfig
    from hclsm.planners.mpc import WorldModelMPC
    from tests.test_planning import _tiny

    model = _tiny("cpu")
    target = torch.tensor([0.6, -0.5])
    obs = {"pixels": np.full((96, 96, 3), 255, np.uint8), "agent_pos": np.array([100.0, 200.0], np.float32)}
    cfg = PlannerConfig(samples=8, iterations=1, elites=2, horizon=5, frameskip=2, seed=0)
    shift, seen = [0.0], []

    class Recorded(ActionCost):  # ActionCost + shift[0]; keeps the shape of every batch of actions it scores
        def __call__(self, traj):
            seen.append(tuple(traj.actions.shape))
            return super().__call__(traj) + shift[0]

    def agent():
        return WorldModelMPC(model, CEM(cfg), lambda s: Recorded(target), relative_step_px=10.0,
                             proposals=lambda cost: target.expand(1, 5, 2).clone(), success_blocks=4,
                             verify_commit=True, execute_steps=3)

    a = agent()  # not predicted to succeed: one block of 2 steps, then a replan
    a.act(obs)
    assert not a.committed and a.last_run == 1 and len(a.queue) == 1
    a.act(obs)
    a.act(obs)
    assert len(a.latencies) == 2 and a.commit_checks == 0
    for passes in (True, False):
        shift[0] = -20.0
        a = agent()
        a.act(obs)
        assert a.committed and len(a.queue) == 7
        shift[0] = -20.0 if passes else 0.0
        seen.clear()
        shifted, warm = [], a.planner.warm_start
        a.planner.warm_start = lambda blocks=1, s=shifted, w=warm: s.append(blocks) or w(blocks)
        for _ in range(3):
            a.act(obs)  # steps 2-4 of the commitment: the check comes before the 4th, after 3 steps ran
        assert a.commit_checks == 1 and seen[0] == (1, 5, 2)
        if passes:
            assert a.commit_aborts == 0 and len(a.latencies) == 1 and len(a.queue) == 4
        else:
            assert a.commit_aborts == 1 and len(a.latencies) == 2 and not a.committed and shifted == [2]
    with pytest.raises(ValueError, match="execute_steps"):
        WorldModelMPC(model, CEM(cfg), lambda s: ActionCost(target), execute_steps=0)


def test_keep_plan_goes_on_with_the_last_plan_unless_another_scores_lower():
    """keep_plan: the second replan also scores the first's plan shifted by the block executed (shift_blocks), so
    the push plan that won goes on when the new proposals are worse; without it, the new replan's best runs."""
    from hclsm.planners import CEM, PlannerConfig
    from hclsm.planners.cem import shift_blocks
    from hclsm.planners.mpc import WorldModelMPC
    from tests.test_planning import _tiny

    model = _tiny("cpu")
    target = torch.tensor([0.6, -0.5])
    obs = {"pixels": np.full((96, 96, 3), 255, np.uint8), "agent_pos": np.array([100.0, 200.0], np.float32)}
    cfg = PlannerConfig(samples=8, iterations=1, elites=2, horizon=3, frameskip=2, seed=0)
    good = torch.stack([target + 0.01 * h for h in range(3)])[None]
    for keep in (True, False):
        calls = iter([good, -good])  # the first replan proposes the good plan, the second only a bad one
        agent = WorldModelMPC(model, CEM(cfg), lambda s: ActionCost(target), relative_step_px=10.0,
                              proposals=lambda cost, c=calls: next(c), keep_plan=keep)
        acts = [model.normalizer.normalize(agent.act(obs).astype(np.float64)) for _ in range(3)]
        assert len(agent.latencies) == 2
        np.testing.assert_allclose(acts[0], good[0, 0].numpy(), atol=1e-5)
        assert (np.abs(acts[2] - good[0, 1].numpy()).max() < 1e-5) == keep, acts[2]
    torch.testing.assert_close(shift_blocks(good[0], 1), good[0, [1, 2, 2]])
    torch.testing.assert_close(shift_blocks(good[0], 5), good[0, [2, 2, 2]])


def test_the_angle_term_gives_a_gradient_where_the_keypoint_distance_is_flat():
    """pose_angle_distance: near 180 deg off, turning the T by 10 deg changes the mean keypoint distance by well
    under 1 px, and with 30 px per rad by about 5 px more; with weight 0 it is pose_distance."""
    from hclsm.geometry import GOAL_POSE
    from hclsm.planners.costs import pose_angle_distance, pose_distance

    goal = torch.tensor(GOAL_POSE, dtype=torch.float64)
    flipped = goal + torch.tensor([0.0, 0.0, math.pi])
    turned = goal + torch.tensor([0.0, 0.0, math.pi - math.radians(10)])
    flat = float(pose_distance(flipped, goal) - pose_distance(turned, goal))
    assert 0 <= flat < 1.0, flat
    gain = float(pose_angle_distance(flipped, goal, 30.0) - pose_angle_distance(turned, goal, 30.0))
    assert abs(gain - flat - 30.0 * math.radians(10)) < 1e-5
    torch.testing.assert_close(pose_angle_distance(turned, goal, 0.0), pose_distance(turned, goal))


def test_p2_agent_options_reach_the_agent_and_bad_values_are_refused(dream_checkpoint):
    import argparse

    from agents import plan_pusht

    args = plan_pusht.make_parser().parse_args(["--checkpoint", str(dream_checkpoint), "--device", "cpu",
                                                "--angle-weight", "30", "--push-commit", "3"])
    agent = plan_pusht.build_agent(args, torch.device("cpu"))[0]
    assert agent.mpc.proposal_blocks == 3 and agent.task_cost["angle_px_per_rad"] == 30.0
    default = plan_pusht.build_agent(plan_pusht.make_parser().parse_args(
        ["--checkpoint", str(dream_checkpoint), "--device", "cpu"]), torch.device("cpu"))[0]
    assert default.mpc.proposal_blocks is None and default.mpc.success_blocks == plan_pusht.SUCCESS_COMMIT_BLOCKS
    assert default.push_primitives.detour and not default.mpc.keep_plan
    old = plan_pusht.build_agent(plan_pusht.make_parser().parse_args(
        ["--checkpoint", str(dream_checkpoint), "--device", "cpu", "--success-commit", "1", "--no-push-detours",
         "--keep-plan"]), torch.device("cpu"))[0]
    assert old.mpc.success_blocks == 1 and not old.push_primitives.detour and old.mpc.keep_plan
    assert not default.mpc.verify_commit  # P2's default; P1's is on (test_goal_state_cost.py)
    assert default.mpc.execute_steps is None  # P2 replans after whole blocks; P1 every 2 steps
    verified = plan_pusht.build_agent(plan_pusht.make_parser().parse_args(
        ["--checkpoint", str(dream_checkpoint), "--device", "cpu", "--verify-commit"]), torch.device("cpu"))[0]
    assert verified.mpc.verify_commit and set(verified.episode_extra()) == {
        "push_plans_executed", "commit_checks", "commit_aborts", "commit_check_s"}
    for parse, bad, msg in ((plan_pusht.angle_weight, "-1", "weight >= 0"), (plan_pusht.angle_weight, "inf", "weight"),
                            (plan_pusht.push_commit, "0", "blocks >= 1"), (plan_pusht.push_commit, "2.5", "blocks")):
        with pytest.raises(argparse.ArgumentTypeError, match=msg):
            parse(bad)


def test_task_cost_scores_an_ensemble_by_its_worst_member(dream_checkpoint, two_block_fits):
    from hclsm.planners.costs import PlannedActions, TaskCost
    from hclsm.training.checkpoint import load_model
    from hclsm.world_model.block_dynamics import BlockPath, EnsemblePath

    model = load_model(dream_checkpoint)
    members = two_block_fits
    now, p = torch.tensor([250.0, 240.0, 0.6]), model.normalizer.unnormalize(torch.tensor([0.0, -0.1]))
    actions = torch.tensor([[[0.0, -0.1]] * 4, [[0.05, 0.0]] * 4, [[-0.1, -0.05]] * 4])
    path = lambda a: a  # noqa: E731  (the agent is at its target)
    with torch.no_grad():
        alone = [TaskCost(model, agent_path=path, block_path=BlockPath(m, now, p, p))(PlannedActions(actions))
                 for m in members]
        both = TaskCost(model, agent_path=path, block_path=EnsemblePath(tuple(members), now, p, p))
        torch.testing.assert_close(both(PlannedActions(actions)), torch.maximum(*alone))
        assert not torch.allclose(alone[0], alone[1])
        for how, expect in (("mean", (alone[0] + alone[1]) / 2), ("median", torch.maximum(*alone))):
            cost = TaskCost(model, agent_path=path, block_path=EnsemblePath(tuple(members), now, p, p), ensemble=how)
            torch.testing.assert_close(cost(PlannedActions(actions)), expect)
    with pytest.raises(ValueError, match="ensemble must be one of"):
        TaskCost(model, ensemble="best")


def test_the_stalled_ensemble_scores_only_replans_where_the_block_has_not_moved(dream_checkpoint):
    """--stalled-ensemble median: the agent's TaskCost takes the median fit once the block reading has moved
    under STALL_PX for STALL_REPLANS replans short of the goal; while it moves, at the goal, or after a reset, the
    worst fit."""
    from agents import plan_pusht
    from hclsm.geometry import GOAL_POSE

    args = plan_pusht.make_parser().parse_args(["--checkpoint", str(dream_checkpoint), "--device", "cpu",
                                                "--stalled-ensemble", "median"])
    agent = plan_pusht.build_agent(args, torch.device("cpu"))[0]
    off = torch.tensor([200.0, 300.0, 0.3], dtype=torch.float64)
    still = [agent._ensemble(off + torch.tensor([0.1 * k, 0.0, 0.0])) for k in range(plan_pusht.STALL_REPLANS + 2)]
    assert still == [{}] * plan_pusht.STALL_REPLANS + [{"ensemble": "median"}] * 2
    assert agent._ensemble(off + torch.tensor([30.0, 0.0, 0.0])) == {}  # it moved
    agent.reset()
    at_goal = torch.as_tensor(GOAL_POSE, dtype=torch.float64)
    assert all(agent._ensemble(at_goal) == {} for _ in range(plan_pusht.STALL_REPLANS + 2))
    default = plan_pusht.build_agent(plan_pusht.make_parser().parse_args(
        ["--checkpoint", str(dream_checkpoint), "--device", "cpu"]), torch.device("cpu"))[0]
    assert all(default._ensemble(off) == {} for _ in range(plan_pusht.STALL_REPLANS + 2))
    assert default.task_cost == {"success_coverage": 0.95, "angle_px_per_rad": 0.0, "ensemble": "worst"}
    with pytest.raises(SystemExit):
        plan_pusht.make_parser().parse_args(["--stalled-ensemble", "best"])


def test_plan_pusht_defaults_p2_to_the_ensemble_and_push_plans_and_p1_slots_to_one_fit(dream_checkpoint, tmp_path):
    from agents import plan_pusht
    from hclsm.world_model.block_dynamics import BlockDynamics, BlockDynamicsConfig, save_block_dynamics

    def agent(*extra):
        args = plan_pusht.make_parser().parse_args(["--checkpoint", str(dream_checkpoint), "--device", "cpu", *extra])
        return plan_pusht.build_agent(args, torch.device("cpu"))[0]

    p2 = agent()
    assert isinstance(p2.block_dynamics, tuple) and len(p2.block_dynamics) == 3
    assert isinstance(p2.push_primitives, PushPrimitives) and p2.mpc.proposals is not None
    assert p2.episode_extra() == {"push_plans_executed": 0}
    p1 = agent("--protocol", "p1", "--goal-cost", "slots")  # P1's slot cost (its default before session 18)
    assert not isinstance(p1.block_dynamics, tuple) and p1.push_primitives is None and p1.mpc.proposals is None
    assert agent("--no-push-primitives").push_primitives is None
    bd = tmp_path / "bd.pt"
    save_block_dynamics(BlockDynamics(BlockDynamicsConfig(hidden=8, layers=1)), bd, {})
    two = agent("--block-dynamics", f"shipped,{bd}")
    assert len(two.block_dynamics) == 2 and two.block_dynamics[1].cfg.hidden == 8
    with pytest.raises(SystemExit, match="does not exist"):
        agent("--block-dynamics", f"shipped,{tmp_path / 'nope.pt'}")
