"""Closed-loop MPC in gym_pusht/PushT-v0 with the shipped HCLSM checkpoint (the main job).

    python agents/plan_pusht.py                                   # P2, 3 episodes, CEM, shipped model
    python agents/plan_pusht.py --protocol p1 --episodes 50       # P1 (25-step goals, 50-step budget)
    python agents/plan_pusht.py --agent oracle-cem --protocol p1  # the planner with a perfect model
    python agents/plan_pusht.py --agent random

Prints a results table and writes, under --out: results.json (rewritten after every episode,
so an interrupted run keeps what finished), one GIF per episode (real frame | the model's
decoding of its current state | its imagined state at the end of the plan), and coverage.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from collections import deque
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from hclsm.eval import protocols  # noqa: E402
from hclsm.geometry import GOAL_POSE, tee_coverage  # noqa: E402
from hclsm.planners import CEM, MPPI, PlannerConfig  # noqa: E402
from hclsm.planners.costs import (  # noqa: E402
    ENSEMBLE_SCORES,
    SUCCESS_COVERAGE,
    GoalCost,
    GoalStateCost,
    TaskCost,
    pose_distance,
    pose_to_world,
)
from hclsm.planners.mpc import WorldModelMPC  # noqa: E402
from hclsm.planners.push_primitives import PushPrimitives, reach_plan  # noqa: E402
from hclsm.world_model.agent_dynamics import AgentDynamics, AgentPath  # noqa: E402
from hclsm.world_model.block_dynamics import BlockPath, EnsemblePath  # noqa: E402

P2_SIZES = dict(samples=128, iterations=4, elites=16, horizon=8, frameskip=5)  # 40-step look-ahead
# (session 15's push plans and block-dynamics ensemble are unmeasured at this size: every GPU call was refused)
# Without a GPU one imagine of the small preset over 40 steps takes 0.7 / 1.5 / 5.7 s for 8 / 32 / 128
# candidates (2026-12-13, 1 thread). With the agent and block dynamics the P2 cost needs no imagining
# (TaskCost.reads_imagination), and 128 x 4 at horizon 8 replans in 0.28 s on this CPU (session 13), but it
# solved 5 of seeds 1000-1019 (0.833 avg max reward) against 4 (0.773) for the CPU sizes below at 89 ms.
# Horizon 5, not the oracle's 8: with the pose refiner, P2 seeds 1000-1019 on this CPU (session 12), 5/20 solved and
# 0.860 avg max reward at horizon 5 against 2/20 and 0.764 at 8 (0.92 vs 1.29 s per replan). On seeds 1000-1009
# alone 8 looked better (2/10, 0.866 against 1/10, 0.776): ten episodes do not separate the two.
P2_SIZES_CPU = dict(samples=16, iterations=3, elites=4, horizon=5, frameskip=5)
# oracle-cem plans on the CPU simulator whatever the device: the design that solved 20/20 P2 seeds (README)
ORACLE_P2_SIZES = dict(samples=64, iterations=3, elites=8, horizon=8, frameskip=5)
P1_SIZES = dict(samples=300, iterations=30, elites=30, horizon=5, frameskip=5)  # DINO-WM / LeWM protocol
# The hclsm agent plans moves of at most this many px per action block, not targets anywhere on the table:
# the offline data moves the target at most 40 px from the agent per step, and on targets the table over
# the model's heads were off by more than the truth moved (benchmarks/planner_actions.py). P1 with the
# shipped model, 10 val20 pairs, CEM 64 x 3 (2026-12-15, CPU): final distance 16.88 absolute, 10.59 / 8.88 /
# 10.21 with 40 / 20 / 10 px; P2, 3 CPU episodes: avg max reward 0.010 absolute, 0.047 with 20 px.
# With the block dynamics (session 11) 20 px per 5-step block is too slow: the data's agent covers ~360 px
# in 25 steps, 20 px moves at most 200 px in P1's 50. With them, CPU, 2026-12-15: P1 (50 pairs, CEM 64 x 3,
# horizon 3) 0.36 at 20 px, 0.40 at 60, 0.34 at 100; P2 (3 episodes, the CPU default) avg max reward 0.042
# at 20 px, 0.660 (1 of 3 solved) at 60.
RELATIVE_STEP_PX = 60.0
# --pose-turns N: the pose refiner also starts from the reader's pose turned by 360/N deg, 2 x that, ...
# (RefinedReader turns). With 4: P1's 100 pairs at 300 x 30 on this CPU (2026-12-20, session 25) 91/100 as with 1
# (held-out pair 41, whose corner goal was misread, now solved; val20 pair 0 lost, read as well as before, its plan
# diverging from step 20); frames read over 20 deg off in val20 + val20b 7 of 960 against 18. P2's 50 seeds with 4
# (CPU, session 26): 38/50, 0.986, every seed as without it. P1 over planner seeds 0-4 (eager, CPU, session 40):
# 445/500 against 443, 6 pairs won (4 of them pair 41) and 4 lost. Off by default: no significant closed-loop gain in
# either protocol, for three more refiner passes per reading.
POSE_TURNS = 1
# The costs count imagined block motion only once the agent path (agent dynamics) has come this close to the
# T (hclsm.planners.costs.contact_gate). P1, 50 val20 pairs, CEM 64 x 3, horizon 3, shipped model, reader and
# agent dynamics (2026-12-15, CPU): success 0.34 with the gate at 45 px, 0.24 without (README).
CONTACT_PX = 45.0
# A stall: the reading of the block pose has moved less than STALL_PX (mean T-keypoint distance) over the last
# STALL_REPLANS replans while short of the goal (--stalled-ensemble). The guess behind it: scored by its worst fit,
# a push near the goal looks worse than touching nothing. The stall probe later showed other causes (push plans
# that hit the T on their way, and replans that drop a good plan; hclsm.planners.push_primitives.detours), and the
# median while stalled solved 5 of P2 seeds 1000-1019 against 7 (CPU, 2026-12-18, README, session 17).
STALL_PX, STALL_REPLANS = 2.0, 4
# P2: blocks of a plan that every fit predicts to pass 0.95 coverage to execute before replanning (--success-commit).
# With push detours, P2's 50 seeds on this CPU (2026-12-18): 37/50, 0.983 avg max reward; replanning after one
# block: 20/50, 0.942; without detours 32/50, 0.961 (README, session 17)
SUCCESS_COMMIT_BLOCKS = 8


# P1: env steps of a plan to execute before replanning, and between a commitment's checks (--execute-steps). In P1's
# misses a push's first block left the T 14-17 px from where every block-dynamics fit put it, and the plan ran on
# (benchmarks/p1_pair_trace.py, session 45). At the protocol's 300 x 30, planner seeds 0-4, 100 pairs each: with 2,
# 94, 90, 95, 91, 92 (462/500); with 3, 94, 93, 91, 90, 88 (456/500); whole blocks 92, 85, 88, 88, 90 (443/500).
# 2 against whole blocks: 28 pairs won and 9 lost, sign test p = 0.003; against 3: 16 won, 10 lost (the H100
# machine's CPU and this one, which give the same results pair for pair; README, session 45)
P1_EXECUTE_STEPS = 2
# P1's state cost scores only the env steps left in the 50-step budget (--budget-cost; GoalStateCost.steps_left). In
# P1's misses the plan near the end still counted a success due after the budget (benchmarks/p1_pair_trace.py, val20
# 24: the T 23 px off at step 40 and the agent 148 px away). At 300 x 30 with a replan every 2 steps, planner seeds
# 0-4, 100 pairs each: 97, 91, 96, 95, 95 (474/500) against 94, 90, 95, 91, 92 (462/500) without; 14 pairs won and 2
# lost, sign test p = 0.004; pairs solved within 25 steps play exactly as before (README, session 46)
P1_BUDGET_COST = True
# P1's state cost: the agent's share of the distance outside the success test (--goal-agent-weight). P1's 50 val20
# pairs, CEM 16 x 3, horizon 5, CPU (2026-12-18, README, session 18): 30/50 at 1 (32 at 64 x 3), 35 at 0.3, 39 and 35
# (planner seeds 0 and 1) at 0.1, 36 at 0
GOAL_AGENT_WEIGHT = 0.1


class RandomAgent:
    def __init__(self, seed: int = 0):
        self.seed, self.rng = seed, np.random.default_rng(seed)
        self.latencies: list[float] = []

    def reset(self, episode: int | None = None, **_):
        if episode is not None:  # each episode's actions depend on (seed, episode) alone, as the planners'
            self.rng = np.random.default_rng([self.seed, episode])

    def act(self, obs, env):
        return self.rng.uniform(0, 512, 2).astype(np.float32)


class ModelAgent:
    """WorldModelMPC with the protocol's cost: from the goal image GoalStateCost or GoalCost (P1, `goal_cost`
    "state" or "slots"), or TaskCost (P2).

    Both costs shift imagined agent readings by the agent head's error on the observed obs["agent_pos"]
    (correct_agent). With a `reader` (hclsm.world_model.state_reader, or a pose_refiner.RefinedReader) they also shift imagined block poses
    by the pose head's error on the present frame as the reader reads it, and P1's goal agent position and
    block pose are the reader's reading of the goal image, not the heads'. With `agent_dynamics` the agent
    is predicted from obs["agent_pos"] and the imagined actions; with `block_dynamics` as well, the block
    is rolled from the reader's present pose along that agent path, not taken from the pose head."""

    def __init__(self, model, planner, protocol: str, device, compile_step: bool = False,
                 goal_weights: dict | None = None, relative_step_px: float | None = RELATIVE_STEP_PX,
                 correct_agent: bool = True, reader=None, agent_dynamics=None, contact_px: float | None = None,
                 block_dynamics=None, fine_step: tuple[float, float] | None = None,
                 task_cost: dict | None = None, push_primitives: PushPrimitives | None = None,
                 proposal_blocks: int | None = None, keep_plan: bool = False, stalled_ensemble: str | None = None,
                 success_blocks: int | None = None, goal_cost: str = "slots", goal_state_cost: dict | None = None,
                 search_one_fit: bool = False, verify_commit: bool = False, cuda_graph: bool | None = None,
                 graph_plan: bool = False, execute_steps: int | None = None, budget: int | None = None):
        # P1: "slots" (GoalCost: the world model's imagined final state) or "state" (GoalStateCost: P1's distance
        # along the agent and block dynamics' paths, which needs both and the reader), and GoalStateCost's settings
        if goal_cost not in ("slots", "state"):
            raise ValueError(f"goal_cost must be 'slots' or 'state', got {goal_cost!r}")
        if goal_cost == "state" and (reader is None or agent_dynamics is None or block_dynamics is None):
            raise ValueError("goal_cost 'state' reads the goal with the state reader and rolls the agent and block "
                             "dynamics: it needs all three")
        self.goal_cost, self.goal_state_cost = goal_cost, goal_state_cost or {}
        self.goal_agent_px: torch.Tensor | None = None  # P1: the goal image's agent position (px), as read
        # P2: TaskCost's settings (success_coverage, angle_px_per_rad, ensemble, ...), as goal_weights are P1's
        self.task_cost = task_cost or {}
        self.stalled_ensemble = stalled_ensemble  # P2: TaskCost's ensemble while the block stalls (_ensemble)
        self.readings: deque = deque(maxlen=STALL_REPLANS + 1)  # the block poses read at the last replans
        self.model, self.protocol, self.device, self.reader = model, protocol, device, reader
        # (step px, within px): plan moves of at most `step` px per block once the present block pose is within
        # `within` px (mean T-keypoint distance) of the goal pose, else relative_step_px
        self.relative_step_px, self.fine_step = relative_step_px, fine_step
        self.agent_dynamics = agent_dynamics  # hclsm.world_model.agent_dynamics: the costs' agent_path
        # hclsm.world_model.block_dynamics: the costs' block_path (needs the reader and agent dynamics)
        self.block_dynamics = block_dynamics
        self.contact_px = contact_px  # the costs' contact gate (needs agent dynamics)
        self.correct_agent = correct_agent  # the costs' agent_offset from obs["agent_pos"]
        self.goal_cost_args, self.goal_weights = None, goal_weights or {}
        # P2: push plans around the block's present pose, scored beside CEM's plan (hclsm.planners.push_primitives)
        self.push_primitives = push_primitives
        self.mpc = WorldModelMPC(model, planner, self._make_cost, device=device, compile_step=compile_step,
                                 relative_step_px=relative_step_px,
                                 proposals=self._push_plans if push_primitives is not None else None,
                                 proposal_blocks=proposal_blocks, keep_plan=keep_plan, success_blocks=success_blocks,
                                 search_cost=self._one_fit if search_one_fit else None,
                                 verify_commit=verify_commit, cuda_graph=cuda_graph, graph_plan=graph_plan,
                                 execute_steps=execute_steps)
        self.latencies = self.mpc.latencies
        # P1's state cost: the episode's budget of env steps (protocols.P1_BUDGET), so that plans score only the
        # steps it has left (GoalStateCost.steps_left); None: every planned step counts
        self.budget, self.steps = budget, 0

    def _make_cost(self, state):
        offsets = self._offsets(state)
        if self.protocol == "p2":
            cost = TaskCost(self.model, **offsets, **self.task_cost | self._ensemble(offsets["block_now"]))
        elif self.goal_cost == "state" and offsets["block_path"] is not None:
            left = None if self.budget is None else torch.tensor(self.budget - self.steps, device=self.device)
            cost = GoalStateCost(self.model, self.goal_agent_px, self.goal_cost_args["goal_pose"], offsets["agent_path"],
                                 offsets["block_path"], offsets["block_now"], **self.goal_state_cost, steps_left=left)
        else:  # (the state cost before the first observed agent position too: no agent path to roll yet)
            cost = GoalCost(self.model, **self.goal_cost_args, **self.goal_weights, **offsets)
        if self.fine_step is not None and self.relative_step_px is not None and cost.block_now is not None:
            # read by WorldModelMPC._targets after this call, at the same replan
            near = pose_distance(cost.block_now, cost.goal_pose.to(cost.block_now.device)).item() < self.fine_step[1]
            self.mpc.relative_step_px = self.fine_step[0] if near else self.relative_step_px
        return cost

    @staticmethod
    def _one_fit(cost):
        """The cost with an ensemble's block path (EnsemblePath) cut to its first fit (BlockPath), for CEM's search
        (WorldModelMPC search_cost): a third of the block-dynamics work per candidate with three fits. Costs
        without one are returned as they are."""
        path = getattr(cost, "block_path", None)
        if not isinstance(path, EnsemblePath):
            return cost
        one = BlockPath(path.members[0], path.block_now, path.p_prev, path.p_now)
        return dataclasses.replace(cost, block_path=one)

    def _ensemble(self, block_now: torch.Tensor | None) -> dict:
        """{"ensemble": stalled_ensemble} while the block stalls short of the goal (STALL_PX, STALL_REPLANS), else
        {} (task_cost's ensemble)."""
        if self.stalled_ensemble is None or block_now is None:
            return {}
        self.readings.append(block_now.detach().double().cpu())
        goal = torch.as_tensor(GOAL_POSE, dtype=torch.float64)
        stalled = (len(self.readings) == self.readings.maxlen
                   and float(pose_distance(self.readings[0], self.readings[-1])) < STALL_PX
                   and float(tee_coverage(self.readings[-1], goal)) < self.task_cost.get("success_coverage",
                                                                                           SUCCESS_COVERAGE))
        return {"ensemble": self.stalled_ensemble} if stalled else {}

    def _push_plans(self, cost) -> torch.Tensor | None:
        """(P, H, 2) normalised push plans around the cost's present block pose (P2, or P1's state cost, with a
        reader), else None; in P1 one more, the walk to the goal image's agent position (reach_plan)."""
        if cost.block_now is None or not (self.protocol == "p2" or isinstance(cost, GoalStateCost)):
            return None
        agent = torch.as_tensor(self.mpc.agent_px[-1], dtype=torch.float32) if self.mpc.agent_px else None
        block, H = cost.block_now.float(), self.mpc.planner.cfg.horizon
        px = self.push_primitives.plans(block, H, agent)
        if isinstance(cost, GoalStateCost) and agent is not None:
            px = torch.cat([reach_plan(block, cost.goal_agent, H, agent), px])
        return self.model.normalizer.normalize(px).float()

    def _offsets(self, state) -> dict:
        """The heads' errors on the present: agent_offset from obs["agent_pos"] (if correct_agent), pose_offset
        from the reader's reading of the last frame (if a reader); None where there is nothing to read. And
        agent_path, the agent dynamics from the observed positions, when there are dynamics and a position; and
        block_path, the block dynamics rolled from the reader's present pose along that path, when there are
        block dynamics, a reader and an agent path."""
        agent = pose = path = None
        if self.correct_agent and self.mpc.observed_agent_pos is not None:
            agent = self.mpc.observed_agent_pos - self.model.agent_position(state)[0].float()
        block_now = None  # the block's present pose (contact gate, block path): the reader's, else the pose head's
        if self.reader is not None and self.mpc.frames:
            _, read = self.reader.read(self._frame(self.mpc.frames[-1]))
            pose, block_now = read[0] - pose_to_world(self.model.block_pose(state)[0]), read[0]
        elif self.contact_px is not None and self.agent_dynamics is not None:
            block_now = pose_to_world(self.model.block_pose(state)[0])
        blocks = None
        if self.agent_dynamics is not None and self.mpc.agent_px:
            path = self._agent_path()
            if self.block_dynamics is not None and self.reader is not None:
                dyn = self.block_dynamics
                blocks = (EnsemblePath(dyn, block_now, path.p_prev, path.p_now) if isinstance(dyn, tuple)
                          else BlockPath(dyn, block_now, path.p_prev, path.p_now))
        return {"agent_offset": agent, "pose_offset": pose, "agent_path": path, "block_now": block_now,
                "contact_px": self.contact_px, "block_path": blocks}

    def _agent_path(self) -> AgentPath:
        """(K, H, 2) normalised actions -> (K, H, 2) normalised agent positions, from the last two observed
        positions and the last executed action (before any: as if the agent had been holding still there)."""
        norm, dev = self.model.normalizer, self.device
        hist = [torch.as_tensor(p, dtype=torch.float32, device=dev) for p in self.mpc.agent_px]
        p_now, p_prev = hist[-1], hist[0]
        a_prev = p_now
        if self.mpc.actions:
            a_prev = norm.unnormalize(torch.as_tensor(self.mpc.actions[-1], dtype=torch.float32, device=dev))
        return AgentPath(self.agent_dynamics, norm, p_now, p_prev, a_prev)

    def _frame(self, pixels: np.ndarray) -> torch.Tensor:
        """(96, 96, 3) uint8 -> (1, 3, 96, 96) on the device."""
        return torch.from_numpy(np.ascontiguousarray(pixels)).permute(2, 0, 1)[None].to(self.device)

    @torch.no_grad()
    def reset(self, goal_image=None, episode: int | None = None, **_):
        self.mpc.reset(episode)
        self.steps = 0
        self.readings.clear()
        self.latencies = self.mpc.latencies
        if goal_image is not None:
            f = self._frame(goal_image)
            g = self.model.observe(f[:, None])
            agent, pose = self.model.agent_position(g)[0], pose_to_world(self.model.block_pose(g)[0])
            if self.reader is not None:
                agent_px, pose = (v[0] for v in self.reader.read(f))
                agent = self.model.normalizer.normalize(agent_px.double()).float()
            self.goal_cost_args = dict(goal_slots=g.slots[0], goal_alive=g.alive[0], goal_agent=agent, goal_pose=pose)
            self.goal_agent_px = self.model.normalizer.unnormalize(agent.double()).float()

    def act(self, obs, env):
        action = self.mpc.act(obs)
        self.steps += 1
        return action

    def episode_extra(self) -> dict:
        """What run_p1 / run_p2 keep in an episode's result: with push primitives, how many of the episode's replans
        executed one; with verify_commit, its commit checks, how many replanned, and their mean time (s)."""
        extra = {"push_plans_executed": self.mpc.proposal_wins} if self.push_primitives is not None else {}
        if self.mpc.verify_commit:
            checks = self.mpc.check_latencies
            extra |= {"commit_checks": self.mpc.commit_checks, "commit_aborts": self.mpc.commit_aborts,
                      "commit_check_s": float(np.mean(checks)) if checks else None}
        return extra

    @torch.no_grad()
    def views(self):
        """(decoded current state, decoded end of plan) as uint8 images, or None before the first plan."""
        st, plan = self.mpc.last_state, self.mpc.last_plan
        if st is None:
            return None
        fs = self.mpc.planner.cfg.frameskip
        end = self.model.imagine(st, plan.repeat_interleave(fs, 0)[None]).last
        imgs = [self.model.render(s)[0].permute(1, 2, 0).clamp(0, 1).cpu().numpy() for s in (st, end)]
        return [(i * 255).astype(np.uint8) for i in imgs]


def build_agent(args, device):
    if args.protocol == "p1":
        sizes = dict(P1_SIZES)
    elif args.agent == "oracle-cem":
        sizes = dict(ORACLE_P2_SIZES)
    else:
        sizes = dict(P2_SIZES if device.type == "cuda" else P2_SIZES_CPU)
    for k in sizes:
        v = getattr(args, k)
        if v is not None:
            sizes[k] = v
    if args.init_std is not None:
        sizes["init_std"] = args.init_std
    try:
        pcfg = PlannerConfig(**sizes, seed=args.seed)
    except ValueError as e:  # --samples 0, --init-std -1, ...: the config's message names the value
        raise SystemExit(f"error: {e}") from None
    if (args.cuda_graph or args.graph_plan) and device.type != "cuda":
        raise SystemExit(f"error: --cuda-graph and --graph-plan need a CUDA device, got --device {device}")
    if args.graph_plan and args.cuda_graph is False:
        raise SystemExit("error: --graph-plan records the search as a CUDA graph; drop --no-cuda-graph")
    planner = (MPPI if args.planner == "mppi" else CEM)(pcfg, device=device)
    if args.agent == "random":
        return RandomAgent(args.seed), None
    if args.agent == "oracle-cem":
        from hclsm.envs.oracle import OracleMPC

        return OracleMPC(CEM(pcfg), mode="task" if args.protocol == "p2" else "goal"), None
    if args.agent.startswith("sb3:"):
        from agents.sb3_agent import SB3Agent

        return SB3Agent(args.agent[4:]), None
    if args.agent != "hclsm":
        raise SystemExit(f"error: unknown --agent {args.agent!r}; use hclsm, random, oracle-cem or sb3:PATH")
    from hclsm.training.checkpoint import CheckpointError, load_model
    from hclsm.world_model.pose_refiner import RefinedReader, load_pose_refiner
    from hclsm.world_model.state_reader import ViewGatedReader, load_reader

    def chosen(value):  # "shipped" -> the default file (None), "none" -> not used (False), else the path
        return None if value == "shipped" else (False if value.lower() == "none" else value)

    def needs(value, possible: bool, option: str, why: str, note: str):
        """A chosen() value that depends on another part: kept where `possible`; else the default switches
        itself off with a note, and a path asked for explicitly is an error that says why."""
        if value is False or possible:
            return value
        if value is not None:
            raise ValueError(f"{option} {why} (or pass {option} none)")
        print(note, file=sys.stderr)
        return False

    try:
        model = load_model(args.checkpoint, device=device)
        reader = chosen(args.reader)
        reader = load_reader(reader, device) if reader is not False else None
        if args.off_table_reader != "none":
            if reader is None:
                raise ValueError("--off-table-reader reads beside the state reader; it needs --reader (or pass "
                                 "--off-table-reader none)")
            reader = ViewGatedReader(reader, load_reader(args.off_table_reader, device))
        refiner = needs(chosen(args.pose_refiner), reader is not None, "--pose-refiner",
                        "refines the reader's reading of the block; it needs --reader", "pose refiner off: it needs the state reader")
        if refiner is not False:
            reader = RefinedReader(reader, load_pose_refiner(refiner, device), turns=args.pose_turns)
        dyn = chosen(args.agent_dynamics)
        dyn = AgentDynamics.load(dyn) if dyn is not False else None
        # the block is rolled from the reader's present pose along the agent dynamics' path
        blocks = needs(chosen(args.block_dynamics), reader is not None and dyn is not None, "--block-dynamics",
                       "rolls the block from the reader's present pose along the agent dynamics' path; it needs "
                       "--reader and --agent-dynamics", "block dynamics off: they need the state reader and the agent dynamics")
        # the shipped ensemble where the cost scores plans by their worst fit: P2, and P1's state cost (the default)
        blocks = load_block_dynamics_option(blocks, args.protocol == "p2" or args.goal_cost != "slots", device)
        if blocks is not None and aoti_dynamics(args, device):
            for fit in blocks if isinstance(blocks, tuple) else (blocks,):
                fit.aoti_step(pcfg.samples)  # the search's batch; the final choice's smaller ones step eagerly
        elif blocks is not None and compile_dynamics(args, device):
            for fit in blocks if isinstance(blocks, tuple) else (blocks,):
                fit.compile_step()
    except (CheckpointError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    goal_cost = "slots"
    if args.protocol == "p1":  # the state cost by default where its parts are there, else the slot cost with a note
        goal_cost = args.goal_cost or ("state" if None not in (reader, dyn, blocks) else "slots")
        if goal_cost == "state" and None in (reader, dyn, blocks):
            raise SystemExit("error: --goal-cost state reads the goal image with the state reader and rolls the agent "
                             "and block dynamics: drop --reader/--agent-dynamics/--block-dynamics none, or use "
                             "--goal-cost slots")
        if goal_cost == "slots" and args.goal_cost is None:
            print("P1 cost: the slot cost (GoalCost); the state cost needs the reader and both dynamics", file=sys.stderr)
    return ModelAgent(model, planner, args.protocol, device, compile_step=args.compile,
                      goal_weights=args.goal_weights, relative_step_px=args.relative_step,
                      correct_agent=args.correct_agent, reader=reader, agent_dynamics=dyn,
                      contact_px=args.contact_px, block_dynamics=blocks, fine_step=args.fine_step,
                      task_cost={"success_coverage": args.success_coverage, "angle_px_per_rad": args.angle_weight,
                                 "ensemble": args.ensemble},
                      proposal_blocks=args.push_commit, keep_plan=args.keep_plan, success_blocks=args.success_commit,
                      stalled_ensemble=args.stalled_ensemble,
                      goal_cost=goal_cost,
                      search_one_fit=args.search_one_fit, verify_commit=verify_commit(args),
                      execute_steps=execute_steps(args),
                      budget=protocols.P1_BUDGET if args.protocol == "p1" and args.budget_cost else None,
                      cuda_graph=args.cuda_graph, graph_plan=args.graph_plan,
                      goal_state_cost={"success_margin": args.goal_margin, "agent_weight": args.goal_agent_weight,
                                       "ensemble": args.ensemble},
                      push_primitives=(PushPrimitives(depths_px=args.push_depths or PushPrimitives.depths_px,
                                                      detour=args.push_detours)
                                       if args.push_primitives and (args.protocol == "p2" or goal_cost == "state")
                                       else None)), model


def load_block_dynamics_option(value, ensemble: bool, device):
    """--block-dynamics after chosen(): False -> None; None (shipped) -> with `ensemble` (P2, P1's state cost) the
    shipped ensemble (three fits, DEFAULT_ENSEMBLE), else (P1's slot cost) the first fit alone (the setting it was
    measured with); "A,B,..." -> an ensemble of those files ("shipped" among them: the first fit); one path -> that fit."""
    from hclsm.world_model.block_dynamics import DEFAULT_ENSEMBLE, load_block_dynamics

    if value is False:
        return None
    if value is None:
        files = DEFAULT_ENSEMBLE if ensemble else (None,)
    else:
        files = tuple(None if f.strip().lower() == "shipped" else f.strip() for f in value.split(","))
    fits = tuple(load_block_dynamics(f, device) for f in files)
    return fits if len(fits) > 1 else fits[0]


GOAL_WEIGHTS = ("w_slots", "w_agent", "w_pose")


def goal_weights(text: str) -> dict:
    """--goal-weights "W_SLOTS,W_AGENT,W_POSE" -> GoalCost's weights; three finite numbers >= 0, not all 0."""
    try:
        w = [float(v) for v in text.split(",")]
    except ValueError:
        w = []
    if len(w) != 3 or not all(np.isfinite(v) and v >= 0 for v in w) or not any(w):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not three comma-separated weights >= 0, not all zero (slot set, agent position, block "
            f"pose per px), e.g. 1,30,0.02 (the default) or 1,0,0 (slots only)")
    return dict(zip(GOAL_WEIGHTS, w, strict=True))


def checked_number(text: str, ok, what: str, cast=float):
    """cast(text) if it parses and ok(value), else an argparse error: "'TEXT' is not {what}"."""
    try:
        v = cast(text)
    except ValueError:
        v = None
    if v is None or not ok(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not {what}")
    return v


def px_or_none(text: str, what: str, example: str) -> float | None:
    """A finite number of px > 0, or "none"; else an argparse error naming `what` and an `example`."""
    if text.strip().lower() == "none":
        return None
    return checked_number(text, lambda v: np.isfinite(v) and v > 0, f"{what} in px > 0 or 'none', e.g. {example}")


def step_px(text: str) -> float | None:
    """--relative-step PX, or "none" (absolute targets)."""
    return px_or_none(text, "a step", f"{RELATIVE_STEP_PX:g} (the default)")


def pose_turns(text: str) -> int:
    """--pose-turns N: a whole number >= 1."""
    return checked_number(text, lambda v: v >= 1, "a whole number >= 1, e.g. 4", cast=int)


def contact_px(text: str) -> float | None:
    """--contact-px PX, or "none" (no contact gate)."""
    return px_or_none(text, "a distance", f"{CONTACT_PX:g} (the default)")


def coverage_fraction(text: str) -> float:
    """--success-coverage C: a number in [0.5, 1]."""
    return checked_number(text, lambda v: 0.5 <= v <= 1.0, f"a coverage in [0.5, 1]; P2's success is "
                          f"{SUCCESS_COVERAGE:g}, e.g. 0.97 asks the plan for a margin")


def angle_weight(text: str) -> float:
    """--angle-weight PX_PER_RAD: a finite number >= 0."""
    return checked_number(text, lambda v: np.isfinite(v) and v >= 0, "a weight >= 0 in px per rad of angle error, e.g. 30")


def agent_weight(text: str) -> float:
    """--goal-agent-weight W: a number in [0, 1]."""
    return checked_number(text, lambda v: 0 <= v <= 1, "a weight in [0, 1], e.g. 0.3")


def goal_margin(text: str) -> float:
    """--goal-margin FRACTION: a number in (0, 2]."""
    return checked_number(text, lambda v: 0 < v <= 2, "a fraction of P1's tolerances in (0, 2], e.g. 0.8")


def push_depths(text: str) -> tuple[float, ...]:
    """--push-depths "D1,D2,...": finite numbers of px > 0."""
    return tuple(checked_number(v, lambda d: np.isfinite(d) and d > 0, "a push depth in px > 0, e.g. 3,8,20")
                 for v in text.split(","))


def push_commit(text: str) -> int:
    """--push-commit BLOCKS: a whole number >= 1."""
    return checked_number(text, lambda v: v >= 1, "a number of blocks >= 1, e.g. 3 (approach, standoff, push)", int)


def env_steps(text: str) -> int | str:
    """--execute-steps STEPS: a whole number >= 1, or "blocks"."""
    if text.strip().lower() == "blocks":
        return "blocks"
    return checked_number(text, lambda v: v >= 1, "a number of env steps >= 1 (e.g. 3) or 'blocks'", int)


def execute_steps(args) -> int | None:
    """--execute-steps as given ("blocks": None, whole blocks), else P1's default (P1_EXECUTE_STEPS) or P2's (whole
    blocks)."""
    if args.execute_steps is None:
        return P1_EXECUTE_STEPS if args.protocol == "p1" else None
    return None if args.execute_steps == "blocks" else args.execute_steps


def verify_commit(args) -> bool:
    """--verify-commit as given, else P1's default (on) or P2's (off)."""
    return args.protocol == "p1" if args.verify_commit is None else args.verify_commit


def aoti_dynamics(args, device: torch.device) -> bool:
    """--aoti-dynamics as given, else on for P1 on a CPU: P1's replan (300 x 30) took 0.87 / 0.95 s with it against
    2.04 / 1.97 s eager, taking turns on this project's 2-core CPU, and P1 stayed at 91/100 (2026-12-22, session 31);
    its package is built once per machine (about 30 s) and cached. Off elsewhere: P2's small searches and CUDA,
    where --compile-dynamics is the default."""
    if args.aoti_dynamics is not None:
        return args.aoti_dynamics
    return device.type == "cpu" and args.protocol == "p1"


def compile_dynamics(args, device: torch.device) -> bool:
    """--compile-dynamics as given, else on with CUDA (an eager block-dynamics step is ~120 kernel launches; P1's
    replan on an H200 with CUDA graphs: 82 ms compiled against 191 ms eager, 2026-12-20) and off on a CPU (a 300 x 25
    rollout took 19.3 ms compiled against 18.6 ms eager on 2 threads, after ~19 s of compiling, 2026-12-19)."""
    return device.type == "cuda" if args.compile_dynamics is None else args.compile_dynamics


def fine_step(text: str) -> tuple[float, float]:
    """--fine-step "PX,WITHIN_PX": two finite numbers > 0."""
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 2 or not all(np.isfinite(x) and x > 0 for x in v):
        raise argparse.ArgumentTypeError(f"{text!r} is not PX,WITHIN_PX, two numbers of px > 0, e.g. 20,20")
    return v


def planner_of(agent):
    """The CEM/MPPI an agent plans with, or None (random, SB3)."""
    return getattr(getattr(agent, "mpc", agent), "planner", None)


def save_gif(path: Path, frames: list[np.ndarray]) -> None:
    from PIL import Image

    if frames:
        ims = [Image.fromarray(f).resize((f.shape[1] * 3, f.shape[0] * 3), Image.NEAREST) for f in frames]
        ims[0].save(path, save_all=True, append_images=ims[1:], duration=100, loop=0)


def plot_coverage(path: Path, results, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for r in results:
        ax.plot(r.coverage, lw=1, label=f"ep {r.index}{' (success)' if r.success else ''}")
    ax.axhline(0.95, color="k", ls="--", lw=0.8, label="success (0.95)")
    ax.set_xlabel("env step")
    ax.set_ylabel("coverage")
    ax.set_ylim(0, 1)
    ax.set_title(title)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def make_parser() -> argparse.ArgumentParser:
    """The command line of this script (also read by benchmarks that build the same agents: build_agent)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--protocol", choices=("p1", "p2"), default="p2")
    p.add_argument("--agent", default="hclsm", help="hclsm | random | oracle-cem | sb3:PATH")
    p.add_argument("--planner", choices=("cem", "mppi"), default="cem")
    p.add_argument("--episodes", type=int, default=None, help="default: 3 (p2), 10 (p1)")
    p.add_argument("--seeds", type=int, default=None, help="first reset seed (p2, default 1000) / pair seed (p1, 0)")
    p.add_argument("--checkpoint", default=None, help="default: the shipped checkpoints/hclsm_default.pt")
    p.add_argument("--data", default=None, help="p1: dataset with environment_state (default: generate 20 episodes)")
    p.add_argument("--samples", type=int)
    p.add_argument("--iterations", type=int)
    p.add_argument("--elites", type=int)
    p.add_argument("--horizon", type=int)
    p.add_argument("--init-std", type=float, default=None,
                   help="the planner's first sampling std per block, in normalised action units (default 0.5)")
    p.add_argument("--frameskip", type=int)
    p.add_argument("--max-steps", type=int, default=300, help="p2 episode length")
    p.add_argument("--seed", type=int, default=0, help="planner RNG seed")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--out", default="out/plan_pusht")
    p.add_argument("--no-video", action="store_true")
    p.add_argument("--goal-weights", type=goal_weights, default=None, metavar="W_SLOTS,W_AGENT,W_POSE",
                   help="p1 with --goal-cost slots: weights of GoalCost's three terms (slot-set distance to the goal image's "
                        "slots, agent-head distance, block-pose keypoint distance per px); default 1,30,0.02")
    p.add_argument("--goal-cost", choices=("slots", "state"), default=None,
                   help="p1, hclsm agent: 'state' (default where the reader and both dynamics are on): GoalStateCost, "
                        "P1's own distance at every step of the agent and block dynamics' paths, with push plans and "
                        "--success-commit as in p2; 'slots' (the default before session 18): GoalCost, the world "
                        "model's imagined final state against the goal image's slots, agent and block")
    p.add_argument("--goal-margin", type=goal_margin, default=1.0, metavar="FRACTION",
                   help="p1 with --goal-cost state: the fraction of P1's tolerances (20 px, 20 deg) that the "
                        "predicted errors must be within to count as success (GoalStateCost.success_margin); default 1")
    p.add_argument("--goal-agent-weight", type=agent_weight, default=GOAL_AGENT_WEIGHT, metavar="W",
                   help="p1 with --goal-cost state: the agent's error's weight in the distance the cost minimises "
                        f"outside the success test (GoalStateCost.agent_weight, in [0, 1]); default {GOAL_AGENT_WEIGHT:g}; "
                        "1: P1's own distance")
    p.add_argument("--budget-cost", action=argparse.BooleanOptionalAction, default=P1_BUDGET_COST,
                   help="p1 with --goal-cost state: score plans only on the env steps left in P1's budget of "
                        f"{protocols.P1_BUDGET} (GoalStateCost.steps_left), so that near the end a plan that would "
                        "pass after the budget scores as one that does not; default on (--no-budget-cost: every "
                        "planned step counts, as before session 46)")
    p.add_argument("--relative-step", type=step_px, default=RELATIVE_STEP_PX, metavar="PX",
                   help="hclsm agent: plan each action block as a move of at most PX px from the previous block's "
                        "target (the offline data's policies move the target at most 40 px from the agent per step); "
                        "'none': targets "
                        f"anywhere on the table (before 2026-12-15). Default {RELATIVE_STEP_PX:g}")
    p.add_argument("--fine-step", type=fine_step, default=None, metavar="PX,WITHIN_PX",
                   help="hclsm agent with --relative-step: moves of at most PX px per block once the present block "
                        "pose is within WITHIN_PX px (mean T-keypoint distance) of the goal; default off")
    p.add_argument("--record", default=None, metavar="DIR",
                   help="write the episodes played (simulator states, actions, rewards; p1: from each pair's start) as a states-only LeRobot "
                        "dataset in DIR (a new folder), which the dynamics fits read (--data DIR); DIR ending in "
                        ".npz: one file of the same arrays, without lerobot's writer (python -m hclsm.data.record "
                        "turns such files into a dataset)")
    p.add_argument("--success-coverage", type=coverage_fraction, default=SUCCESS_COVERAGE, metavar="C",
                   help="p2, hclsm agent: the predicted coverage that the cost counts as success (its -10 bonus); "
                        f"default {SUCCESS_COVERAGE:g}, P2's own threshold")
    p.add_argument("--angle-weight", type=angle_weight, default=0.0, metavar="PX_PER_RAD",
                   help="p2, hclsm agent: add PX_PER_RAD px per rad of the T's angle error to the cost's keypoint "
                        "distance, which is flat in the angle near 180 deg (TaskCost.angle_px_per_rad); default 0")
    p.add_argument("--push-primitives", action=argparse.BooleanOptionalAction, default=True,
                   help="p2 and p1's state cost, hclsm agent (default on): also score push plans to points of the T's "
                        "outline at each replan (hclsm.planners.push_primitives; p1: and a walk to the goal's agent "
                        "position) and execute the best plan")
    p.add_argument("--success-commit", type=push_commit, default=SUCCESS_COMMIT_BLOCKS, metavar="BLOCKS",
                   help="hclsm agent with push primitives: when every fit predicts the best plan passes 0.95 "
                        "coverage (p2) or P1's test (p1), execute up to this many of its blocks before replanning (WorldModelMPC "
                        f"success_blocks); default {SUCCESS_COMMIT_BLOCKS}, the whole plan at the CPU's horizon (5) and "
                        "the GPU's (8); 1: replan after one block, as before 2026-12-18")
    p.add_argument("--execute-steps", type=env_steps, default=None, metavar="STEPS",
                   help="hclsm agent: replan after at most STEPS env steps of a plan (its blocks stay --frameskip "
                        "steps long), and with --verify-commit check a commitment every STEPS steps (WorldModelMPC "
                        f"execute_steps); 'blocks': whole blocks. Default: {P1_EXECUTE_STEPS} in p1 (at 300 x 30, "
                        "planner seeds 0-4: 462 of 500 pairs, 456 with 3, 443 with whole blocks; README, session 45), "
                        "whole blocks in p2")
    p.add_argument("--verify-commit", action=argparse.BooleanOptionalAction, default=None,
                   help="hclsm agent with --success-commit: at each block of a commitment, score the rest of the plan "
                        "from the new frame and replan at once if it no longer passes (WorldModelMPC verify_commit); "
                        "default on in p1 (at 300 x 30: 91 of 100 pairs against 79), off in p2 (121 of 150 seeds "
                        "either way; README, session 21)")
    p.add_argument("--push-depths", type=push_depths, default=None, metavar="D1,D2,...",
                   help="hclsm agent with push primitives: how far past first touch each push plan drives the agent's "
                        "centre, px; default 3,8,20. P1's goals are often 50 px away or more, but 3,8,20,40,70 solved "
                        "34 and 35 of its 50 pairs against 35 and 39 (CPU, 2026-12-18, README, session 18)")
    p.add_argument("--push-detours", action=argparse.BooleanOptionalAction, default=True,
                   help="p2, hclsm agent with push primitives (default on): a push plan whose straight walk to its "
                        "start would hit the T walks round it first (hclsm.planners.push_primitives.detours)")
    p.add_argument("--push-commit", type=push_commit, default=None, metavar="BLOCKS",
                   help="p2, hclsm agent with push primitives: execute this many blocks of a winning push plan "
                        "(3: approach, standoff, first push) before replanning; default: one block, as CEM's plan")
    p.add_argument("--keep-plan", action=argparse.BooleanOptionalAction, default=False,
                   help="p2, hclsm agent with push primitives: also score the rest of the last plan executed, so a "
                        "push goes on unless another plan scores better (WorldModelMPC keep_plan); default off "
                        "(20 of P2's 50 seeds against 19 without, session 17)")
    p.add_argument("--ensemble", choices=sorted(ENSEMBLE_SCORES), default="worst",
                   help="p2 and p1's state cost, with several block-dynamics fits: score a plan by its worst fit's score "
                        "(default), the median or the mean")
    p.add_argument("--search-one-fit", action=argparse.BooleanOptionalAction, default=True,
                   help="hclsm agent with several block-dynamics fits and push primitives (default on): CEM's "
                        "iterations score their candidates with the first fit alone, and the plan executed is the best "
                        "of CEM's and the push plans under the whole ensemble (a third of the work per iteration). On "
                        "this CPU: p1 at 300 x 30, 41/50 pairs and 2.1 s per replan against 40/50 and 5.4 s; p2, "
                        "121 of 150 seeds against 103, 0.44 s per replan against 0.60 (README, sessions 18 and 19)")
    p.add_argument("--stalled-ensemble", choices=sorted(ENSEMBLE_SCORES), default=None,
                   help=f"p2, as --ensemble, at the replans where the block reading has moved less than {STALL_PX:g} "
                        f"px over the last {STALL_REPLANS} replans short of the goal; default: as --ensemble")
    p.add_argument("--no-agent-correction", dest="correct_agent", action="store_false",
                   help="hclsm agent: let the cost read the agent from the agent head alone, not shifted by the "
                        "head's error on the observed obs['agent_pos'] (the default shifts it)")
    p.add_argument("--reader", default="shipped", metavar="PATH",
                   help="hclsm agent: the state reader (python -m hclsm.training.fit_reader) that corrects the pose "
                        "head on the present frame and, in p1, reads the goal image's agent position and block pose; "
                        "'shipped' (default): checkpoints/state_reader.pt; 'none': the model's heads alone")
    p.add_argument("--agent-dynamics", default="shipped", metavar="PATH",
                   help="hclsm agent: the agent's proprioceptive dynamics (python -m hclsm.training.fit_agent_dynamics) "
                        "that the costs predict the agent with, from obs['agent_pos'] and the planned actions, in place "
                        "of the model's agent head; 'shipped' (default): checkpoints/agent_dynamics.json; 'none': "
                        "the head")
    p.add_argument("--block-dynamics", default="shipped", metavar="PATH",
                   help="hclsm agent with the reader and agent dynamics: the learned contact dynamics of the block "
                        "(python -m hclsm.training.fit_block_dynamics) that the costs roll the block with along the "
                        "predicted agent path, in place of the model's pose head; 'shipped' (default): P2 and P1's state cost "
                        "the three checkpoints/block_dynamics_finepush_s*.pt, P1's slot cost checkpoints/block_dynamics.pt; "
                        "'none': the pose head (then --relative-step 20 suits it); "
                        "several comma-separated files (e.g. shipped,runs/bd1.pt): an ensemble, P2 and P1's state cost "
                        "scoring each plan by its worst member")
    p.add_argument("--off-table-reader", default="none", metavar="PATH",
                   help="hclsm agent with the reader: a second state reader fit with the T partly off the table "
                        "(fit_reader --init ... on `generate --policy-mix offtable=1` data); frames where it reads less "
                        "than 97%% of the T in view take its block pose (hclsm.world_model.state_reader.ViewGatedReader)"
                        "; 'none' (default): the state reader alone")
    p.add_argument("--pose-refiner", default="shipped", metavar="PATH",
                   help="hclsm agent with the reader: the pose refiner (python -m hclsm.training.fit_pose_refiner) "
                        "that refines the reader's block pose on the present frame (and P1's goal image) in 3 steps; "
                        "'shipped' (default): checkpoints/pose_refiner.pt; 'none': the reader alone")
    p.add_argument("--pose-turns", type=pose_turns, default=POSE_TURNS, metavar="N",
                   help="hclsm agent with the pose refiner: also refine from the reader's pose turned by 360/N deg, "
                        "2 x that, ... about the T's centroid and keep the refined pose the refiner would move least "
                        f"(RefinedReader turns); 1: the reader's pose only. Default {POSE_TURNS}")
    p.add_argument("--contact-px", type=contact_px, default=CONTACT_PX, metavar="PX",
                   help="hclsm agent with agent dynamics: count imagined block motion only once the predicted agent "
                        f"path has come within PX px of the T's outline; 'none': off. Default {CONTACT_PX:g}")
    p.add_argument("--compile", action="store_true",
                   help="hclsm agent: imagine with torch.compile'd model steps (the first replan compiles, about "
                        "a minute on a CPU; `benchmarks/planning.py --compile` times both)")
    p.add_argument("--cuda-graph", action=argparse.BooleanOptionalAction, default=None,
                   help="hclsm agent on CUDA: replay every cost evaluation as a CUDA graph (hclsm.planners.cuda_graph; "
                        "the first of each shape records one). Default: on with CUDA")
    p.add_argument("--graph-plan", action="store_true",
                   help="hclsm agent on CUDA: replay each replan's whole CEM/MPPI search as one CUDA graph "
                        "(hclsm.planners.cuda_graph.GraphedPlan; its noise drawn in one call). Off by default: on an "
                        "H200 P1's replan took 85 ms with it, 78 ms without (2026-12-20, README)")
    p.add_argument("--compile-dynamics", action=argparse.BooleanOptionalAction, default=None,
                   help="hclsm agent with block dynamics: roll the block with torch.compile'd steps "
                        "(BlockDynamics.compile_step; the first replan compiles). Default: on with CUDA, off on a CPU")
    p.add_argument("--aoti-dynamics", action=argparse.BooleanOptionalAction, default=None,
                   help="hclsm agent with block dynamics: roll the planner's candidates with an AOTInductor package "
                        "of the block step (BlockDynamics.aoti_step; built at the first replan, about 40 s on a 2-core "
                        "CPU, then cached in $HCLSM_CACHE/aoti or ~/.cache/hclsm/aoti). Default: on for P1 on a CPU "
                        "(replans about 2x faster), off elsewhere; replaces --compile-dynamics")
    return p


def main(argv=None) -> dict:
    parser = make_parser()
    args = parser.parse_args(argv)
    if args.record is not None and Path(args.record).exists():
        parser.error(f"--record {args.record} already exists; name a new folder (nothing is overwritten)")
    device = torch.device(args.device)
    if device.type == "cpu" and "OMP_NUM_THREADS" not in os.environ:
        # Planning runs thousands of small ops: one imagine of 16 x 25 took 0.25 s on 1 thread and 3.1 s on
        # 2 threads of this 2-core machine while another process used a core (2026-12-13).
        torch.set_num_threads(1)
    out = Path(args.out) / f"{args.protocol}_{args.agent.replace(':', '_').replace('/', '_')}_{args.planner}"
    out.mkdir(parents=True, exist_ok=True)
    agent, model = build_agent(args, device)
    planner = planner_of(agent)
    if args.protocol == "p2" and device.type != "cuda" and args.agent == "hclsm":
        print(f"no GPU: P2 planner {planner.cfg.samples} x {planner.cfg.iterations}, horizon {planner.cfg.horizon} "
              "blocks (GPU default: 128 x 4, horizon 8); --samples/--iterations/--horizon override it", file=sys.stderr)

    from tqdm import tqdm

    n = args.episodes or (3 if args.protocol == "p2" else 10)
    if args.protocol == "p2":
        seeds = list(range(args.seeds if args.seeds is not None else 1000, (args.seeds or 1000) + n))
        total, items = n, seeds
    else:
        from hclsm.data.clips import PushTClips

        data = args.data
        if data is None:
            data = Path(args.out) / "p1_val_data"
            if not (data / "meta" / "info.json").exists():
                from hclsm.data.generate import generate

                print(f"no --data given: generating 20 held-out episodes into {data}")
                generate(data, episodes=20, seed=424242, workers=1, episode_len=120, overwrite=True)
        items = protocols.p1_pairs(PushTClips.open(data), n=n, seed=args.seeds or 0)
        total = len(items)

    results, videos, view_cache = [], {}, {}
    bar = tqdm(total=total, desc=f"{args.protocol} {args.agent}", unit="ep")
    step_bar = tqdm(total=args.max_steps if args.protocol == "p2" else protocols.P1_BUDGET, desc="  steps",
                    leave=False)
    summary: dict = {}
    t_start = time.perf_counter()

    def frame_hook(k, obs, ag):
        step_bar.update(1)
        if args.no_video:
            return
        row = [obs["pixels"]]
        if hasattr(ag, "views"):
            if len(ag.latencies) != view_cache.get("plans"):  # decode only when a new plan was made
                view_cache.update(plans=len(ag.latencies), views=ag.views())
            if view_cache.get("views") is not None:
                row += view_cache["views"]
        videos.setdefault(k, []).append(np.concatenate(row, 1))

    def on_episode(res):
        nonlocal summary
        results.append(res)
        summary = protocols.summarize(results, args.protocol) | {
            "agent": args.agent, "planner": args.planner, "device": str(device),
            "device_name": torch.cuda.get_device_name(0) if device.type == "cuda" else "cpu",
            "planner_sizes": vars(planner.cfg) if planner else None,
            "checkpoint": args.checkpoint or "shipped", "goal_weights": args.goal_weights,
            "relative_step_px": args.relative_step, "agent_correction": args.correct_agent,
            "reader": args.reader if args.agent == "hclsm" else None,
            "agent_dynamics": args.agent_dynamics if args.agent == "hclsm" else None,
            "contact_px": args.contact_px if args.agent == "hclsm" else None,
            "block_dynamics": args.block_dynamics if args.agent == "hclsm" else None,
            "push_primitives": args.push_primitives if args.agent == "hclsm" and args.protocol == "p2" else None,
            "push_detours": args.push_detours if args.agent == "hclsm" and args.protocol == "p2" else None,
            "success_commit": args.success_commit if args.agent == "hclsm" and args.protocol == "p2" else None,
            "pose_refiner": args.pose_refiner if args.agent == "hclsm" else None,
            "pose_turns": args.pose_turns if args.agent == "hclsm" and args.pose_refiner != "none" else None,
            "fine_step": args.fine_step if args.agent == "hclsm" else None,
            "success_coverage": args.success_coverage if args.agent == "hclsm" else None,
            "push_commit": args.push_commit if args.agent == "hclsm" and args.protocol == "p2" else None,
            "keep_plan": args.keep_plan if args.agent == "hclsm" and args.protocol == "p2" else None,
            "ensemble": args.ensemble if args.agent == "hclsm" and args.protocol == "p2" else None,
            "stalled_ensemble": args.stalled_ensemble if args.agent == "hclsm" and args.protocol == "p2" else None,
            "angle_weight": args.angle_weight if args.agent == "hclsm" and args.protocol == "p2" else None,
            "search_one_fit": args.search_one_fit if args.agent == "hclsm" else None,
            "verify_commit": verify_commit(args) if args.agent == "hclsm" else None,
            "execute_steps": execute_steps(args) if args.agent == "hclsm" else None,
            "wall_s": time.perf_counter() - t_start,
            "date": time.strftime("%Y-%m-%d")}
        (out / "results.json").write_text(json.dumps(
            {"summary": summary, "episodes": [vars(r) for r in results]}, indent=1, default=float))
        if res.index in videos:
            save_gif(out / f"episode_{res.index:03d}.gif", videos.pop(res.index))
        step_bar.reset()
        bar.update(1)
        bar.set_postfix(success=f"{summary['success_rate']:.2f}", max_r=f"{summary['avg_max_reward']:.2f}")

    recorder = None
    if args.record is not None:
        from hclsm.data.record import EpisodeRecorder

        recorder = EpisodeRecorder(f"{args.agent}-{args.planner}")
    try:
        if args.protocol == "p2":
            protocols.run_p2(agent, items, args.max_steps, on_episode, frame_hook,
                             on_step=recorder.step if recorder else None)
        else:
            protocols.run_p1(agent, items, on_episode, frame_hook, on_step=recorder.step if recorder else None)
    except KeyboardInterrupt:
        print(f"\ninterrupted: {len(results)} finished episodes kept in {out / 'results.json'}", file=sys.stderr)
    finally:
        bar.close()
        step_bar.close()
    if recorder is not None and results:
        path = recorder.write(args.record, finished=len(results))
        print(f"recorded {len(results)} episodes, {sum(r.steps for r in results)} real env steps, as a states-only "
              f"dataset in {path}")
    if results:
        plot_coverage(out / "coverage.png", results, f"{args.protocol.upper()} {args.agent} ({args.planner})")
        lat, lat50, lat95 = summary["latency_mean_s"], summary["latency_median_s"], summary["latency_p95_s"]
        lo, hi = summary["success_ci95"]
        print(f"\n| protocol | agent | planner | episodes | success (95% CI) | avg max reward | avg sum reward | "
              f"replan mean / median / p95 | device |\n|---|---|---|---|---|---|---|---|---|\n"
              f"| {args.protocol} | {args.agent} | {args.planner} | {summary['episodes']} | "
              f"{summary['success_rate']:.2f} ({lo:.2f}-{hi:.2f}) | {summary['avg_max_reward']:.3f} | "
              f"{summary['avg_sum_reward']:.2f} | "
              f"{'-' if lat is None else f'{lat * 1000:.0f} / {lat50 * 1000:.0f} / {lat95 * 1000:.0f} ms'} | "
              f"{summary['device_name']} |")
        if "mean_final_distance" in summary:
            print(f"P1 distance (success units; < 1 in position and angle = success): start "
                  f"{summary.get('mean_start_distance', float('nan')):.2f} -> final {summary['mean_final_distance']:.2f}; "
                  f"final errors {summary.get('mean_final_position_error_px', float('nan')):.1f} px, "
                  f"{summary.get('mean_final_angle_error_deg', float('nan')):.1f} deg")
        print(f"wrote {out}/results.json, coverage.png{'' if args.no_video else ', episode GIFs'}")
    return summary


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    main()
