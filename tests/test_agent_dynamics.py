"""The agent's proprioceptive dynamics: fitted on tiny data, they predict gym_pusht's agent; file errors; use in costs."""

import json

import numpy as np
import pytest
import torch

from hclsm.data.clips import PushTClips
from hclsm.envs import pusht_sim
from hclsm.training.fit_agent_dynamics import episodes_of, main
from hclsm.world_model.agent_dynamics import AgentDynamics


def test_dynamics_fitted_on_tiny_data_predict_the_simulators_agent_over_20_steps(tiny_dataset, tmp_path):
    """Fitted on the 6-episode dataset, a 20-step rollout of fresh random targets from a fresh reset
    stays within 1e-3 px of gym_pusht's agent (copy-last is tens of px off)."""
    out = tmp_path / "dyn.json"
    record = main(["--data", str(tiny_dataset[0]), "--out", str(out)])
    assert record["held_out_rms_px"] < 1e-3 < 1.0 < record["copy_last_rms_px"]
    dyn = AgentDynamics.load(out)
    env = pusht_sim.make_env(max_episode_steps=None)
    obs, _ = env.reset(seed=123)
    rng = np.random.default_rng(5)
    # two steps first, so the rollout starts with a real velocity
    a0 = obs["agent_pos"] + rng.uniform(-40, 40, 2)
    obs1, *_ = env.step(a0.astype(np.float32))
    a1 = obs1["agent_pos"] + rng.uniform(-40, 40, 2)
    obs2, *_ = env.step(a1.astype(np.float32))
    targets = np.clip(obs2["agent_pos"] + np.cumsum(rng.uniform(-30, 30, (20, 2)), 0), 20, 490)
    truth = []
    for a in targets:
        o, *_ = env.step(a.astype(np.float32))
        truth.append(o["agent_pos"])
    t = lambda x: torch.as_tensor(np.asarray(x, np.float64))  # noqa: E731
    pred = dyn.rollout(t(obs2["agent_pos"]), t(obs1["agent_pos"]), t(a1), t(targets)[None])[0]
    err = (pred - t(np.array(truth))).norm(dim=-1)
    assert err.max() < 1e-3, err
    assert (t(np.array(truth)) - t(obs2["agent_pos"])).norm(dim=-1).max() > 20  # the agent really moved


def test_dynamics_files_are_checked(tmp_path, tiny_dataset):
    with pytest.raises(ValueError, match="does not exist; fit one"):
        AgentDynamics.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="is not JSON"):
        AgentDynamics.load(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text(json.dumps({"format": "something-else", "coef": [1, 2]}))
    with pytest.raises(ValueError, match="not an agent-dynamics file"):
        AgentDynamics.load(tmp_path / "other.json")
    with pytest.raises(ValueError, match="too few"):
        AgentDynamics.fit([(np.zeros((3, 2)), np.zeros((3, 2)))])
    # a fitted file loads back to the same coefficients
    eps = episodes_of(PushTClips.open(tiny_dataset[0]))
    good = AgentDynamics.fit(eps)
    good.save(tmp_path / "d.json")
    assert AgentDynamics.load(tmp_path / "d.json").coef == good.coef


def test_costs_predict_the_agent_with_the_agent_path_when_given(dream_checkpoint):
    from hclsm.planners.costs import GoalCost, TaskCost, pose_to_world
    from hclsm.training.checkpoint import load_model

    model = load_model(dream_checkpoint)
    st = model.observe(torch.full((1, 1, 3, 96, 96), 1.0))
    state = st.index(torch.zeros(3, dtype=torch.long))
    actions = torch.tensor([[[0.5, 0.5]] * 2, [[-0.5, 0.0]] * 2, [[0.0, 0.0]] * 2])
    traj = model.rollout(state, actions)
    torch.testing.assert_close(traj.actions, actions)
    at_target = lambda a: a  # noqa: E731  (an agent that is always at its target)
    goal = dict(goal_slots=st.slots[0], goal_alive=st.alive[0], goal_agent=torch.tensor([0.5, 0.5]),
                goal_pose=torch.tensor([256.0, 256.0, 0.0]))
    with torch.no_grad():
        c_path = GoalCost(model, **goal, w_slots=0.0, w_pose=0.0, agent_path=at_target)(traj)
        torch.testing.assert_close(c_path, 30.0 * ((actions[:, -1] - goal["goal_agent"]) ** 2).sum(-1))
        # TaskCost: the approach term measures from the path's agent, not the head's
        t_path, t_head = TaskCost(model, agent_path=at_target)(traj), TaskCost(model)(traj)
        head_px = model.normalizer.unnormalize(model.agent_position(traj)[:, -1])
        block = pose_to_world(model.block_pose(traj))[:, -1, :2]
        diff = 0.5 * ((model.normalizer.unnormalize(actions[:, -1]) - block).norm(dim=-1)
                      - (head_px - block).norm(dim=-1)) / 256.0
        torch.testing.assert_close(t_path - t_head, diff, rtol=1e-4, atol=1e-5)


def test_a_graphed_cost_reads_each_replans_agent_path(dream_checkpoint):
    """CUDA graphs replay a cost recorded once and copy every tensor of the new cost into the recorded one's
    buffers (hclsm.planners.cuda_graph). The agent path's present must be among those tensors, or every replay
    would predict the agent from the first replan's position. Emulated here on the CPU with the same helpers."""
    from hclsm.planners.costs import GoalCost
    from hclsm.planners.cuda_graph import _clone, _tensors
    from hclsm.training.checkpoint import load_model
    from hclsm.world_model.agent_dynamics import AgentPath

    model = load_model(dream_checkpoint)
    dyn = AgentDynamics((0.7, -0.1, 0.3, 0.1, 0.0))
    st = model.observe(torch.full((1, 1, 3, 96, 96), 1.0))
    traj = model.rollout(st.index(torch.zeros(2, dtype=torch.long)), torch.zeros(2, 3, 2))

    def cost(x):
        p = torch.tensor([x, 200.0])
        return GoalCost(model, goal_slots=st.slots[0], goal_alive=st.alive[0], goal_agent=torch.zeros(2),
                        goal_pose=torch.tensor([256.0, 256.0, 0.0]), agent_path=AgentPath(dyn, model.normalizer, p, p, p))

    first, second = cost(100.0), cost(400.0)
    recorded = _clone(first, torch.device("cpu"))
    for dst, src in zip(_tensors(recorded), _tensors(second), strict=True):
        if dst is not None:
            dst.copy_(src)
    with torch.no_grad():
        torch.testing.assert_close(recorded(traj), second(traj))
        assert not torch.allclose(first(traj), second(traj))
