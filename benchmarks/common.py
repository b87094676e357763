"""Shared bits of the benchmark scripts: where results go and how a row is recorded."""

from __future__ import annotations

import datetime
import json
import platform
from pathlib import Path

import torch

RESULTS = Path(__file__).resolve().parent / "results"


def split_at_dashes(argv: list[str]) -> tuple[list[str], list[str]]:
    """A command line "OWN... -- PASSED..." -> (OWN, PASSED): the script's own options and those it hands on
    (to agents/plan_pusht.py's parser, say); no "--": all its own."""
    if "--" not in argv:
        return list(argv), []
    i = argv.index("--")
    return list(argv[:i]), list(argv[i + 1:])


def device_name() -> str:
    if torch.cuda.is_available():
        return torch.cuda.get_device_name(0)
    return f"CPU ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def write_result(name: str, result: dict, markdown: str, out_dir: Path | None = None) -> Path:
    """Write <name>.json and <name>.md (with device and date) and print the markdown."""
    out_dir = Path(out_dir or RESULTS)
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = {"device": device_name(), "date": datetime.date.today().isoformat()}
    (out_dir / f"{name}.json").write_text(json.dumps(meta | result, indent=2))
    md = f"{markdown}\n\n_device: {meta['device']}; date: {meta['date']}_\n"
    (out_dir / f"{name}.md").write_text(md)
    print(md)
    return out_dir / f"{name}.json"


def write_json(path: str | Path, obj) -> None:
    """obj as indented JSON at path, its folder made first."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(obj, indent=1))


class WatchedAgent:
    """Wraps a plan_pusht ModelAgent for the P2 harness (hclsm.eval.protocols.run_p2): `state` is the real env's
    state (hclsm.envs.pusht_sim.get_state) before each action, `watch_costs(fn)` passes each cost the MPC makes
    (one per replan) through fn, and `before_act()` runs once `state` is set. At each reset `episode` is the reset's
    planner-noise key and `goal_state` P1's goal state (None in P2), and `before_reset()` runs before the agent's
    own reset. What the agent reports passes
    through (latencies, mpc, episode_extra)."""

    def __init__(self, agent):
        self.agent, self.state, self.episode, self.goal_state = agent, None, None, None

    def watch_costs(self, fn) -> None:
        make = self.agent.mpc.make_cost
        self.agent.mpc.make_cost = lambda model_state: fn(make(model_state))

    @property
    def latencies(self):
        return self.agent.latencies

    @property
    def mpc(self):
        return self.agent.mpc

    def episode_extra(self) -> dict:
        return getattr(self.agent, "episode_extra", dict)()

    def reset(self, **kw):
        self.episode, self.goal_state = kw.get("episode"), kw.get("goal_state")
        self.before_reset()
        self.agent.reset(**kw)

    def before_reset(self) -> None:
        pass

    def before_act(self) -> None:
        pass

    def act(self, obs, env):
        from hclsm.envs import pusht_sim

        self.state = pusht_sim.get_state(env)
        self.before_act()
        return self.agent.act(obs, env)


def run_p2_wrapped(wrap, episodes: int, seeds: int, out: str, rest: list[str]) -> dict:
    """agents/plan_pusht.py's P2 on CPU without GIFs (plan_pusht options `rest`), its agent passed through
    wrap(agent) -> the agent to play (a WatchedAgent; wrap raises SystemExit for an agent it cannot watch).
    Returns plan_pusht.main's summary."""
    from agents import plan_pusht

    build = plan_pusht.build_agent

    def build_wrapped(a, device):
        agent, model = build(a, device)
        return wrap(agent), model

    plan_pusht.build_agent = build_wrapped
    try:
        return plan_pusht.main(["--protocol", "p2", "--episodes", str(episodes), "--seeds", str(seeds),
                                "--out", out, "--no-video", "--device", "cpu", *rest])
    finally:
        plan_pusht.build_agent = build
