"""Exact restore, replay, goal images and ground-truth masks around gym_pusht."""

import numpy as np
import pytest

from hclsm.data.policies import Policy
from hclsm.envs import pusht_sim as ps


def _record(seed=3, steps=120, kind="pusher"):
    env = ps.make_env(max_episode_steps=None)
    env.reset(seed=seed)
    pol = Policy(kind=kind, noise=3.0, rng=np.random.default_rng(seed))
    states, actions, contacts = [ps.get_state(env)], [], []
    for _ in range(steps):
        a = pol(states[-1])
        _, _, _, _, info = env.step(a)
        actions.append(a)
        contacts.append(info["n_contacts"])
        states.append(ps.get_state(env))
    return np.array(states), np.array(actions), np.array(contacts)


def test_restore_is_bit_exact():
    states, _, _ = _record(steps=30)
    env = ps.make_env()
    env.reset(seed=0)
    for s in states[::7]:
        ps.restore(env, s)
        np.testing.assert_array_equal(ps.get_state(env), s)


def test_restore_and_replay_reproduces_recorded_block_poses():
    states, actions, contacts = _record(steps=150)
    assert (contacts > 0).sum() > 10, "the recorded episode must actually push the block"
    env = ps.make_env(max_episode_steps=None)
    env.reset(seed=123)  # a different episode first: nothing may leak from it
    ps.restore(env, states[0])
    for t, a in enumerate(actions):
        env.step(a)
        err = np.abs(ps.get_state(env)[:3] - states[t + 1][:3]).max()
        assert err < 1e-6, f"step {t}: block pose off by {err}"
    # mid-episode state through replay equals the recording too
    ps.restore_by_replay(env, states[0], actions[:80])
    assert np.abs(ps.get_state(env) - states[80]).max() < 1e-6


def test_gym_pusht_reset_to_state_is_off_which_is_why_restore_exists():
    env = ps.make_env(obs_type="state")
    obs, _ = env.reset(options={"reset_to_state": [100.0, 100.0, 300.0, 300.0, 1.2]})
    assert np.linalg.norm(obs[2:4] - [300.0, 300.0]) > 5.0
    s = np.array([300.0, 300.0, 1.2, 0, 0, 0, 100.0, 100.0, 0, 0])
    ps.restore(env, s)
    np.testing.assert_allclose(ps.get_state(env)[:3], [300.0, 300.0, 1.2], atol=1e-9)


def test_masks_cover_agent_and_block_pixels():
    states, _, _ = _record(steps=60)
    env = ps.make_env()
    env.reset(seed=0)
    for s in states[::15]:
        ps.restore(env, s)
        img = ps.observe(env)["pixels"].astype(int)
        m = ps.object_masks(s)
        assert m.shape == (96, 96)
        # gym_pusht: agent RoyalBlue ring + lighter core; block LightSlateGray outline + lighter
        # grey fill; goal LightGreen; white background. Classify the rendered pixels by colour.
        r, g, b = img[..., 0], img[..., 1], img[..., 2]
        blue = (b - r > 80) & (g < 200)
        green = (g - r > 60) & (g - b > 60)
        grey = (np.abs(r - g) < 25) & (np.abs(g - b) < 30) & (r < 225) & ~blue
        assert blue.sum() > 5 and grey.sum() > 30
        assert (m[blue] == ps.AGENT).mean() > 0.9
        assert (m[grey] == ps.BLOCK).mean() > 0.9
        assert (m[green] == ps.GOAL).mean() > 0.9
        white = (img > 245).all(-1)
        assert (m[white] == ps.BACKGROUND).mean() > 0.95


def test_tee_in_view_is_the_share_of_the_tee_the_image_shows():
    from hclsm.geometry import tee_in_view

    assert tee_in_view([256.0, 256.0, 0.7]) == pytest.approx(1.0)
    assert tee_in_view([0.0, 256.0, 0.0]) == pytest.approx(0.5)  # the T is symmetric about its stem's axis
    assert tee_in_view([700.0, 256.0, 1.0]) == 0.0
    # against the ground-truth masks: the block's pixels at a pose pushed partly off the table, over the same T's in
    # full view (the agent and the goal drawn out of its way)
    def block_pixels(pose):
        state = np.array([*pose, 0.0, 0.0, 0.0, 60.0, 60.0, 0.0, 0.0])
        return (ps.object_masks(state, size=192, goal_pose=np.array([-500.0, -500.0, 0.0])) == ps.BLOCK).sum()

    for pose in ([530.0, 300.0, 1.6], [300.0, 500.0, 0.4], [520.0, 20.0, 2.5]):
        shown = block_pixels(pose) / block_pixels([256.0, 256.0, pose[2]])
        assert 0.05 < tee_in_view(pose) < 0.95 and shown == pytest.approx(tee_in_view(pose), abs=0.04)


def test_goal_image_shows_the_goal_state_and_has_no_side_effect():
    states, _, _ = _record(steps=40)
    env = ps.make_env()
    env.reset(seed=0)
    ps.restore(env, states[0])
    goal = states[-1]
    img = ps.render_goal_image(env, goal)
    np.testing.assert_array_equal(ps.get_state(env), states[0])
    img = img.astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    grey = (np.abs(r - g) < 25) & (np.abs(g - b) < 30) & (r < 225) & ~((b - r > 80) & (g < 200))
    m = ps.object_masks(goal)
    assert grey.sum() > 30 and (m[grey] == ps.BLOCK).mean() > 0.9


def test_restore_rejects_bad_state():
    env = ps.make_env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        ps.restore(env, np.zeros(5))
    with pytest.raises(ValueError, match="non-finite"):
        ps.restore(env, np.full(10, np.nan))


def test_blocks_policy_holds_each_target_for_a_block_and_moves_it_at_most_block_step():
    from hclsm.data.policies import BLOCK_STEPS

    states, actions, contacts = _record(seed=1, steps=200, kind="blocks")
    pol = Policy(kind="blocks", noise=3.0, rng=np.random.default_rng(1))
    blocks = actions.reshape(-1, BLOCK_STEPS, 2)
    assert (blocks == blocks[:, :1]).all(), "a target must be held for BLOCK_STEPS steps"
    moves = np.linalg.norm(np.diff(blocks[:, 0], axis=0), axis=1)
    assert moves.max() <= pol.block_step + 1e-3 and moves.max() > 0.3 * pol.block_step
    assert np.linalg.norm(actions[0] - states[0, 6:8]) <= pol.block_step + 1e-3  # first block: from the agent
    assert (contacts > 0).sum() > 20, "blocks of moves aimed near the block must push it (seed 1: 97% contact)"
