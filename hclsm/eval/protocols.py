"""The evaluation protocols of shared/EVAL.md, for any agent with `reset(**info)` and `act(obs, env)`.

P1 (goal reaching, 25-step goals, 50-step budget, pairs from validation episodes, exact restores)
P2 (the standard task: reset seeds 1000..1049, 300 steps, success = any is_success)

Both write results after every episode (`on_episode`), so an interrupted run keeps what finished.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from hclsm.envs import pusht_sim

P1_OFFSET, P1_BUDGET, P1_POS_TOL, P1_ANGLE_TOL = 25, 50, 20.0, math.pi / 9


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


@dataclass
class P1Pair:
    episode: int
    start: int
    first_state: np.ndarray  # (10,) the episode's first frame
    actions: np.ndarray  # (start, 2) recorded actions up to the start frame
    goal_state: np.ndarray  # (10,)


def p1_pairs(clips, n: int = 50, seed: int = 0) -> list[P1Pair]:
    """n (start, goal) pairs from the episodes of `clips` (a PushTClips with env_state): start = frame i,
    goal = the recorded state 25 steps later. Deterministic for a seed."""
    if not clips.has_env_state:
        raise ValueError("P1 needs observation.environment_state to restore frames exactly; lerobot/pusht lacks it. "
                         "Use a dataset from `python -m hclsm.data.generate`.")
    cands = [(int(e), i) for e in clips.episodes for i in range(int(clips.ep_len[e]) - P1_OFFSET)]
    if not cands:
        raise ValueError(f"no episode is longer than {P1_OFFSET} steps")
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(cands), size=min(n, len(cands)), replace=False)
    pairs = []
    for j in sorted(pick):
        e, i = cands[j]
        ep = clips.episode(e)
        pairs.append(P1Pair(e, i, ep["env_state"][0], ep["action"][:i], ep["env_state"][i + P1_OFFSET]))
    return pairs


def p1_errors(state: np.ndarray, goal: np.ndarray) -> tuple[float, float]:
    """(||(agent xy, block xy) - goal|| in px, wrapped block-angle error in rad)."""
    err = np.concatenate([state[6:8] - goal[6:8], state[:2] - goal[:2]])
    return float(np.linalg.norm(err)), abs((state[2] - goal[2] + math.pi) % (2 * math.pi) - math.pi)


def p1_success(state: np.ndarray, goal: np.ndarray) -> bool:
    pos, ang = p1_errors(state, goal)
    return pos < P1_POS_TOL and ang < P1_ANGLE_TOL


def p1_distance(state: np.ndarray, goal: np.ndarray) -> float:
    """The success test made continuous: position error per 20 px + angle error per pi/9 (< 1 each = success)."""
    pos, ang = p1_errors(state, goal)
    return pos / P1_POS_TOL + ang / P1_ANGLE_TOL


@dataclass
class EpisodeResult:
    index: int
    success: bool
    steps: int
    max_reward: float
    sum_reward: float
    coverage: list[float] = field(default_factory=list)
    latencies: list[float] = field(default_factory=list)
    extra: dict = field(default_factory=dict)


def start_p1_pair(env, pair: P1Pair, agent) -> dict:
    """Put `env` at the pair's exact start state and reset `agent` with its goal image and goal state -> the first
    observation."""
    pusht_sim.restore_by_replay(env, pair.first_state, pair.actions)
    goal_img = pusht_sim.render_goal_image(env, pair.goal_state)
    # render_goal_image restores the current state by value; replay again for the exact contact state
    pusht_sim.restore_by_replay(env, pair.first_state, pair.actions)
    # the planner's noise from the pair itself (its episode and start frame), not its place in a list of pairs
    agent.reset(goal_image=goal_img, goal_state=pair.goal_state, episode=pair.episode * 100_000 + pair.start)
    return pusht_sim.observe(env)


def run_p1(agent, pairs: list[P1Pair], on_episode: Callable | None = None, frame_hook: Callable | None = None,
           on_step: Callable | None = None):
    """on_step as run_p2's: (k, env state before the step (10,), action, reward, info, done) after every env step
    of pair k, done at its success or at the budget's last step."""
    env = pusht_sim.make_env(max_episode_steps=None)
    env.reset(seed=0)
    results = []
    for k, pair in enumerate(pairs):
        obs = start_p1_pair(env, pair, agent)
        start_distance = p1_distance(pusht_sim.get_state(env), pair.goal_state)  # what doing nothing scores
        ok, t, covs = p1_success(pusht_sim.get_state(env), pair.goal_state), 0, []
        while not ok and t < P1_BUDGET:
            before = pusht_sim.get_state(env) if on_step else None
            action = agent.act(obs, env)
            obs, r, _, _, info = env.step(action)
            covs.append(float(info["coverage"]))
            t += 1
            ok = p1_success(pusht_sim.get_state(env), pair.goal_state)
            if on_step:
                on_step(k, before, action, float(r), info, ok or t == P1_BUDGET)
            if frame_hook:
                frame_hook(k, obs, agent)
        final = pusht_sim.get_state(env)
        pos, ang = p1_errors(final, pair.goal_state)
        res = EpisodeResult(k, ok, t, max(covs, default=0.0), sum(covs), covs, list(getattr(agent, "latencies", [])),
                            {"episode": pair.episode, "start": pair.start, "start_distance": start_distance,
                             "final_distance": p1_distance(final, pair.goal_state),
                             "final_position_error_px": pos, "final_angle_error_deg": math.degrees(ang),
                             **getattr(agent, "episode_extra", dict)()})
        results.append(res)
        if on_episode:
            on_episode(res)
    return results


def run_p2(agent, seeds: list[int], max_steps: int = 300, on_episode: Callable | None = None,
           frame_hook: Callable | None = None, on_step: Callable | None = None):
    """on_step(k, env state before the step (10,), action, reward, info, done) after every env step of episode
    k (hclsm.data.record.EpisodeRecorder.step)."""
    env = pusht_sim.make_env(obs_type="pixels_agent_pos", max_episode_steps=max_steps)
    results = []
    for k, seed in enumerate(seeds):
        obs, _ = env.reset(seed=seed)
        agent.reset(episode=seed)  # the planner's noise from (its seed, this reset seed): no carry-over
        rewards, covs, success = [], [], False
        for _ in range(max_steps):
            before = pusht_sim.get_state(env) if on_step else None
            action = agent.act(obs, env)
            obs, r, terminated, truncated, info = env.step(action)
            rewards.append(float(r))
            covs.append(float(info["coverage"]))
            success |= bool(info["is_success"])
            if on_step:
                on_step(k, before, action, float(r), info, bool(terminated or truncated))
            if frame_hook:
                frame_hook(k, obs, agent)
            if terminated or truncated:
                break
        res = EpisodeResult(k, success, len(rewards), max(rewards), sum(rewards), covs,
                            list(getattr(agent, "latencies", [])),
                            {"seed": seed, **getattr(agent, "episode_extra", dict)()})
        results.append(res)
        if on_episode:
            on_episode(res)
    return results


def summarize(results: list[EpisodeResult], protocol: str) -> dict:
    n = len(results)
    s = sum(r.success for r in results)
    lat = np.array([x for r in results for x in r.latencies]) if results else np.array([])
    out = {"protocol": protocol, "episodes": n, "success_rate": s / n if n else float("nan"),
           "success_ci95": wilson(s, n),
           "avg_max_reward": float(np.mean([r.max_reward for r in results])) if n else float("nan"),
           "avg_sum_reward": float(np.mean([r.sum_reward for r in results])) if n else float("nan"),
           "latency_mean_s": float(lat.mean()) if lat.size else None,
           # beside the mean: on a GPU the first replan compiles the block dynamics and records CUDA graphs (seconds)
           "latency_median_s": float(np.median(lat)) if lat.size else None,
           "latency_p95_s": float(np.percentile(lat, 95)) if lat.size else None}
    if protocol == "p2":
        out["pc_success"] = 100.0 * out["success_rate"]
    if protocol == "p1" and n:
        # distance in success units (< 1 in position and angle = success); start = what doing nothing scores
        for key in ("start_distance", "final_distance", "final_position_error_px", "final_angle_error_deg"):
            vals = [r.extra[key] for r in results if key in r.extra]
            if vals:
                out[f"mean_{key}"] = float(np.mean(vals))
    return out
