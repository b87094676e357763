"""Tools around `gym_pusht/PushT-v0`: exact state save/restore, goal images, ground-truth object masks.

This is one of the two places (with `hclsm.envs.dream` and `agents/`) that touch gym_pusht.

State layout used everywhere in the project
-------------------------------------------
`env_state` (10,) float64: block x, y, angle, block vx, vy, angular velocity, agent x, y, agent vx, vy
             -> `observation.environment_state` (float64 so that a restore is bit-exact)
`agent_pos` (2,) = env_state[6:8] -> `observation.state` (float32, as in lerobot/pusht)

Why not `reset(options={"reset_to_state": ...})`: gym_pusht sets the block position before
its angle, and pymunk turns the body about its centre of gravity, so the restored block is
off by tens of pixels; it also drops every velocity and runs one physics step. `restore`
sets the angle first, then the position, then the velocities, and runs no step.
"""

from __future__ import annotations

import os

os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import cv2  # noqa: E402
import gym_pusht  # noqa: E402,F401  (registers gym_pusht/PushT-v0)
import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from hclsm.geometry import GOAL_POSE, tee_polygons  # noqa: E402,F401

ENV_ID = "gym_pusht/PushT-v0"
ENV_STATE_DIM = 10
WORLD_SIZE = 512.0
SUCCESS_COVERAGE = 0.95

# Label ids of `object_masks`.
BACKGROUND, GOAL, BLOCK, AGENT = 0, 1, 2, 3
OBJECT_NAMES = ("background", "goal", "block", "agent")


def make_env(obs_type: str = "pixels_agent_pos", max_episode_steps: int = 300, **kwargs) -> gym.Env:
    """`gym.make("gym_pusht/PushT-v0")` with the project's defaults (96x96 observations)."""
    return gym.make(ENV_ID, obs_type=obs_type, max_episode_steps=max_episode_steps, **kwargs)


def _core(env: gym.Env):
    return env.unwrapped


def get_state(env: gym.Env) -> np.ndarray:
    """Full simulator state (10,) float64 (layout in the module docstring)."""
    e = _core(env)
    return np.array(
        [*e.block.position, e.block.angle, *e.block.velocity, e.block.angular_velocity,
         *e.agent.position, *e.agent.velocity],
        dtype=np.float64,
    )


def check_state(env_state) -> np.ndarray:
    env_state = np.asarray(env_state, dtype=np.float64)
    if env_state.shape != (ENV_STATE_DIM,):
        raise ValueError(
            f"env_state must have shape ({ENV_STATE_DIM},) = [block x, y, angle, block vx, vy, omega, agent x, y, "
            f"agent vx, vy], got {env_state.shape}. Datasets from hclsm.data.generate carry it as "
            "observation.environment_state; lerobot/pusht does not."
        )
    if not np.isfinite(env_state).all():
        raise ValueError(f"env_state has non-finite values: {env_state}")
    return env_state


def restore(env: gym.Env, env_state, seed: int | None = None) -> None:
    """Put `env` exactly into a saved state: angle before position, velocities too, no physics step.

    A fresh pymunk space is built (`_setup`) after the wrapper-level `reset`, so nothing from
    the previous episode or from reset's random placement (cached contacts) leaks in. The
    restored bodies equal the saved ones bit for bit; replaying recorded actions from an
    episode's first frame reproduces the episode exactly (tests/test_pusht_sim.py). Restoring
    mid-contact cannot bring back pymunk's warm-start impulses: use `restore_by_replay` when a
    mid-episode state must evolve exactly as recorded.
    """
    s = check_state(env_state)
    env.reset(seed=seed)
    e = _core(env)
    e._setup()
    e.block.angle = float(s[2])
    e.block.position = s[0:2].tolist()
    e.block.velocity = s[3:5].tolist()
    e.block.angular_velocity = float(s[5])
    e.agent.position = s[6:8].tolist()
    e.agent.velocity = s[8:10].tolist()
    e.space.reindex_shapes_for_body(e.block)
    e.space.reindex_shapes_for_body(e.agent)
    e._last_action = None


def restore_by_replay(env: gym.Env, first_state, actions) -> None:
    """Restore an episode's first frame, then replay `actions` (K, 2): the exact state after them,
    pymunk's contact caches included. Actions are float32, as recorded: gym_pusht's PD step
    computes in the action's dtype, so a float64 replay drifts."""
    restore(env, first_state)
    for a in np.asarray(actions, dtype=np.float32).reshape(-1, 2):
        env.step(a)


def observe(env: gym.Env) -> dict:
    """The observation gym_pusht would return now (without stepping)."""
    return _core(env).get_obs()


def coverage(env: gym.Env) -> float:
    """Fraction of the goal region covered by the block (PushT's reward is this / 0.95, clipped)."""
    return float(_core(env)._get_coverage())


def render_goal_image(env: gym.Env, env_state) -> np.ndarray:
    """96x96x3 uint8 image of a goal state, rendered with the env's own renderer.

    The env's own state is saved and restored around the render, so this has no side effect.
    """
    saved = get_state(env)
    restore(env, env_state)
    img = _core(env)._render()
    restore(env, saved)
    return img


def object_masks(env_state, size: int = 96, goal_pose=GOAL_POSE, supersample: int = 4) -> np.ndarray:
    """Ground-truth label map (size, size) int64 of {background, goal, block, agent}.

    Drawn like gym_pusht draws the scene (goal, then agent, then block on top), at
    `size * supersample` pixels, then each output pixel takes the label covering most of it.
    Pixel row = y, column = x (gym_pusht's pygame frame has y pointing down the image).
    """
    hi = size * supersample
    k = hi / WORLD_SIZE
    layers = np.zeros((4, hi, hi), dtype=np.float32)
    layers[BACKGROUND] = 1.0
    paint = np.zeros((hi, hi), dtype=np.uint8)

    def fill(label: int, draw) -> None:
        paint[:] = 0
        draw(paint)
        m = paint.astype(bool)
        layers[:, m] = 0.0
        layers[label, m] = 1.0

    def polys(pose, outline: bool):
        # gym_pusht draws each block polygon with a 2 px fat outline (512-px frame); the goal has none.
        def draw(img):
            for p in tee_polygons(pose):
                pts = np.round(p * k * 16).astype(np.int32)
                cv2.fillPoly(img, [pts], 1, cv2.LINE_8, 4)
                if outline:
                    cv2.polylines(img, [pts], True, 1, max(1, int(round(4 * k))), cv2.LINE_8, 4)
        return draw

    fill(GOAL, polys(goal_pose, outline=False))
    env_state = check_state(env_state)
    ax, ay = env_state[6:8]
    fill(AGENT, lambda img: cv2.circle(img, (int(round(ax * k * 16)), int(round(ay * k * 16))),
                                       int(round(15 * k * 16)), 1, -1, cv2.LINE_8, 4))
    fill(BLOCK, polys(env_state[:3], outline=True))
    area = layers.reshape(4, size, supersample, size, supersample).mean(axis=(2, 4))
    return area.argmax(axis=0).astype(np.int64)
