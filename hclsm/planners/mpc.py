"""Receding-horizon agents with `act(obs) -> action` (gym_pusht units, [0, 512]^2).

`WorldModelMPC` keeps the last few real frames + actions, re-encodes them with
`model.observe` at each replan, and plans with CEM/MPPI on `model.imagine`; it executes
`execute_blocks` blocks of the plan (frameskip env steps each), or at most `execute_steps` env steps,
before replanning. A cost whose `reads_imagination` is False (P2's TaskCost with agent and block
dynamics) gets the planned actions alone (`PlannedActions`), and the world model imagines nothing for it.
With `proposals` (push plans, hclsm.planners.push_primitives) the plan executed is the best of CEM's and the
proposed ones under the same cost, and with `search_cost` CEM's own iterations may score with a cheaper one.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

import numpy as np
import torch

from hclsm.planners.cem import CEM, chain_blocks, chain_steps, shift_blocks
from hclsm.planners.cuda_graph import GraphedPlan, GraphedRolloutCost, evaluate, reads_imagination

# A plan cost below this has the success bonus (-10) at its best step under every fit: without it a P2 cost is above
# -2.5 (keypoint distance >= 0, -2 x coverage, a tenth more of that at the last step, the approach term >= 0) and a P1
# one (hclsm.planners.costs.p1_cost) >= 0; with it, a P1 cost is below -8
SUCCESS_COST = -5.0
COMPILE_BACKEND = "inductor"  # torch.compile backend of compile_step (tests use "eager": tracing only, fast)


def normalised_step(normalizer, px: float, device=None) -> torch.Tensor:
    """(2,) the size of a `px`-pixel move in the normalised action units of `normalizer` (per axis)."""
    span = np.asarray(normalizer.high, dtype=np.float64) - np.asarray(normalizer.low, dtype=np.float64)
    return torch.as_tensor(2.0 * px / span, dtype=torch.float32, device=device)


def blocks_begun(steps: int, frameskip: int) -> int:
    """The blocks of frameskip env steps that `steps` executed steps of a plan have begun (a part block counts)."""
    return -(-steps // frameskip)


class WorldModelMPC:
    def __init__(self, model, planner: CEM, make_cost: Callable, context: int = 3, execute_blocks: int = 1,
                 device: str | torch.device = "cpu", cuda_graph: bool | None = None, compile_step: bool = False,
                 relative_step_px: float | None = None, proposals: Callable | None = None,
                 proposal_blocks: int | None = None, keep_plan: bool = False, success_blocks: int | None = None,
                 search_cost: Callable | None = None, verify_commit: bool = False, graph_plan: bool = False,
                 execute_steps: int | None = None):
        """cuda_graph: replay each cost evaluation (a planner iteration's rollout + cost, the proposals' scoring, a
        commitment check) as a CUDA graph (default: on a CUDA device; hclsm.planners.cuda_graph). graph_plan: with
        cuda_graph, replay each replan's whole search as one graph instead (cuda_graph.GraphedPlan: the same
        search, its noise drawn in one call, so not the same draws as the per-iteration ones). compile_step: imagine with `model.compiled_step()` (fused
        kernels; the first replan compiles, ~1 min on a CPU), the start state's history padded to the
        model's window so every step has one shape. relative_step_px: plan each block's target as a move of
        at most this many px from the previous block's (`chain_blocks`, anchored at the last executed action,
        before the first at obs["agent_pos"], else the agent head's reading), not anywhere on the table: the
        offline data never moves the target more than 40 px from the agent, so far targets are actions the
        model never saw. proposals: cost -> (P, H, 2) normalised absolute block targets or None, scored at each
        replan in one batch with CEM's plan by the same cost; the best of them all is executed
        (hclsm.planners.push_primitives). `proposal_wins` counts the replans a proposal won. proposal_blocks: how
        many blocks of a winning proposal to execute before the next replan (default execute_blocks): a push plan
        is [approach, standoff, push, ...], and replanning after its approach alone let the next replan's best of
        ~240 near-equal plans be another one, so the agent could walk from approach point to approach point. Not P2's
        default: 3 solved 4 of P2 seeds 1000-1019 against 7 with 1 (2026-12-18, README, session 16). keep_plan:
        with proposals, also score the rest of the plan executed last (`shift_blocks`), so a push plan goes on
        unless another plan scores better: without it, P2 seed 1002's agent circled the T at 0.905 coverage from
        step 115 to 300, through the same approach points every 35 steps, never touching it (replan log,
        2026-12-18). Not P2's default: 20 of its 50 seeds against 19 without (README, session 17). success_blocks:
        with proposals, when the plan executed scores below SUCCESS_COST (P2's
        TaskCost: every fit predicts it passes 0.95 coverage; P1's GoalStateCost: P1's test), execute this many of
        its blocks before replanning:
        in P2 seed 1002 with push detours, the agent picked a plan that really reached 0.959 at steps 150, 200 and
        250, and replanned after its first block each time (benchmarks/p2_stall_probe.py, 2026-12-18). With 8 (the
        whole plan) P2's 50 seeds: 37/50 against 20/50 with push detours, 32/50 against 19/50 without (CPU,
        README, session 17); P1's 50 pairs with the state cost: 30/50 against 23/50 (README, session 18).
        search_cost: cost -> a cheaper cost that CEM's iterations score with (e.g. one block-dynamics fit of an
        ensemble); the plan executed is still the best of CEM's and the proposals under `cost`. verify_commit: while
        a success_blocks commitment runs, at each block boundary re-read the present (make_cost on the new frame)
        and score the rest of the committed plan (`shift_blocks`); replan at once if it no longer scores below
        SUCCESS_COST. The commitment's blocks were chosen from a prediction several blocks long: P1's misses
        (session 19's trace) pushed the T to 26-58 px of its goal, then walked the rest of the plan, to the
        agent's goal position, before the next replan. `commit_checks` / `commit_aborts` count them. P1's default
        (agents/plan_pusht.py): at 300 x 30 it solved 91 of 100 pairs against 79, at 16 x 3 78 against 77; in P2 121
        of 150 seeds either way (CPU, README, session 21). execute_steps: execute at most this many env steps of a
        plan before the next replan (the plan keeps its blocks of frameskip steps; the next warm start drops the
        block that began), and check a verify_commit commitment every this many steps, scoring the steps it has
        left: in P1's misses a push's first block left the T 14-17 px from where every fit put it, and the plan
        ran on (val20 24, 22; benchmarks/p1_pair_trace.py, session 45). None: whole blocks, checks at block
        boundaries."""
        if execute_steps is not None and execute_steps < 1:
            raise ValueError(f"execute_steps must be >= 1 env step (or None for whole blocks), got {execute_steps}")
        self.execute_steps = execute_steps
        if relative_step_px is not None and not relative_step_px > 0:
            raise ValueError(f"relative_step_px must be > 0 px (or None for absolute targets), got {relative_step_px}")
        if proposal_blocks is not None and proposal_blocks < 1:
            raise ValueError(f"proposal_blocks must be >= 1 (or None for execute_blocks), got {proposal_blocks}")
        self.relative_step_px, self.proposals, self.proposal_blocks = relative_step_px, proposals, proposal_blocks
        if success_blocks is not None and success_blocks < 1:
            raise ValueError(f"success_blocks must be >= 1 (or None), got {success_blocks}")
        self.keep_plan, self.success_blocks, self.search_cost = keep_plan, success_blocks, search_cost
        if verify_commit and success_blocks is None:
            raise ValueError("verify_commit checks a success_blocks commitment: set success_blocks too")
        self.verify_commit = verify_commit
        self.model, self.planner, self.make_cost = model, planner, make_cost
        self.context, self.execute_blocks, self.device = context, execute_blocks, torch.device(device)
        use_graph = self.device.type == "cuda" if cuda_graph is None else cuda_graph
        if use_graph and self.device.type != "cuda":
            raise ValueError(f"cuda_graph=True needs a CUDA device, got {self.device}")
        self.step = model.compiled_step(COMPILE_BACKEND) if compile_step else None
        self.graphed = GraphedRolloutCost(model, step=self.step) if use_graph else None
        if graph_plan and not use_graph:
            raise ValueError("graph_plan records the search as a CUDA graph: it needs cuda_graph on a CUDA device")
        self.graph_plan = GraphedPlan(model, planner, step=self.step) if graph_plan else None
        self.reset()

    def reset(self, episode: int | None = None) -> None:
        """A new episode; episode (its reset seed or pair index) reseeds the planner's noise (CEM.reset)."""
        self.frames: deque = deque(maxlen=self.context)
        self.actions: deque = deque(maxlen=self.context)
        self.queue: list[np.ndarray] = []
        self.planner.reset(episode)
        self.latencies: list[float] = []
        self.check_latencies: list[float] = []  # verify_commit's checks (not replans: not in latencies)
        self.last_plan: torch.Tensor | None = None
        self.last_state = None
        self.observed_agent_pos: torch.Tensor | None = None  # (2,) normalised obs["agent_pos"] at the last replan
        self.agent_px: deque = deque(maxlen=2)  # (2,) px obs["agent_pos"] of the last two steps (agent dynamics)
        self.proposal_wins = 0
        self.last_run = self.execute_blocks  # blocks of the last plan executed
        self.committed = False  # the queue holds a success_blocks commitment (verify_commit checks it)
        self.commit_checks = self.commit_aborts = 0
        self.queued = 0  # steps the last replan queued (execute_steps: the steps of it run so far = queued - queue)

    def _state(self):
        f = torch.from_numpy(np.stack(self.frames)).permute(0, 3, 1, 2)[None].to(self.device)
        acts = list(self.actions)[-(len(self.frames) - 1):] if len(self.frames) > 1 else []
        a = torch.tensor(np.array(acts), dtype=torch.float32).reshape(1, -1, 2).to(self.device)
        return self.model.observe(f, a if len(acts) else None)

    def _anchor_step(self, state) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """(anchor (2,), step (2,)) of this replan's relative targets (`chain_blocks`), normalised; (None, None) for
        absolute targets."""
        if self.relative_step_px is None:
            return None, None
        if self.actions:
            anchor = torch.as_tensor(np.asarray(self.actions[-1]), dtype=torch.float32, device=self.device)
        elif self.observed_agent_pos is not None:  # no action yet: where the agent is
            anchor = self.observed_agent_pos.clamp(-1.0, 1.0)
        else:  # nor an observed position: where the agent head puts it (normalised action units)
            anchor = self.model.agent_position(state)[0].float().clamp(-1.0, 1.0)
        return anchor, normalised_step(self.model.normalizer, self.relative_step_px, self.device)

    def _targets(self, anchor: torch.Tensor | None, step: torch.Tensor | None) -> Callable[[torch.Tensor], torch.Tensor]:
        """The map from the planner's (K, H, 2) blocks to the targets executed and imagined: the identity
        (absolute targets) or `chain_blocks` from this replan's anchor (_anchor_step)."""
        if anchor is None:
            return lambda blocks: blocks
        return lambda blocks: chain_blocks(blocks, anchor, step)

    def _scores(self, cand: torch.Tensor, cost, state) -> torch.Tensor:
        """(C, H, 2) absolute normalised block targets -> (C,) `cost` of each, in one batch: on the world model's
        imagination from `state`, or on the planned actions alone where the cost reads no imagination."""
        return self._step_scores(cand.repeat_interleave(self.planner.cfg.frameskip, 1), cost, state)

    def _step_scores(self, actions: torch.Tensor, cost, state) -> torch.Tensor:
        """(C, L, 2) absolute normalised targets, one per env step -> (C,) `cost` of each, as `_scores`."""
        return self._evaluate(self._rows(state, actions.shape[0], cost), cost, actions)

    def _rows(self, state, n: int, cost):
        """`state` repeated to n rows for the world model's rollout, its history padded to the model's window where
        the step is compiled (one shape for every step); None where `cost` reads no imagination."""
        if not reads_imagination(cost):
            return None
        rep = state.index(torch.zeros(n, dtype=torch.long, device=self.device))
        return rep.padded(self.model.cfg.history) if self.step is not None else rep

    def _evaluate(self, rep, cost, actions: torch.Tensor) -> torch.Tensor:
        """(K,) `cost` of (K, L, 2) actions from `rep` (K rows), replayed as a CUDA graph where there are graphs."""
        if self.graphed is not None:
            return self.graphed(rep, cost, actions)
        return evaluate(self.model, rep, cost, actions, self.step)

    def _best_of(self, plan: torch.Tensor, proposed: torch.Tensor, cost, state) -> tuple[torch.Tensor, bool, float]:
        """plan (H, 2) and proposed (P, H, 2) absolute normalised targets -> the (H, 2) of them that `cost` scores
        lowest, all scored in one batch (the plan first, so it wins ties), whether a proposal won, and its cost."""
        cand = torch.cat([plan[None], proposed]).clamp(-1.0, 1.0)
        c = self._scores(cand, cost, state)
        i = int(torch.where(torch.isfinite(c), c, torch.full_like(c, float("inf"))).argmin())
        self.proposal_wins += i > 0
        return cand[i], i > 0, float(c[i])

    def _read_agent(self, obs: dict) -> None:
        """observed_agent_pos from obs["agent_pos"]: read by _targets and by make_cost, both only where a cost is
        made (a replan or a commit check)."""
        if obs.get("agent_pos") is not None:
            pos = self.model.normalizer.normalize(self.agent_px[-1])
            self.observed_agent_pos = torch.as_tensor(pos, dtype=torch.float32, device=self.device)

    def _commitment_holds(self, obs: dict) -> bool:
        """verify_commit: whether the rest of the committed plan, scored from the present, still passes (see
        __init__). Called at a block boundary of a commitment, after at least one of its blocks ran."""
        t0 = time.perf_counter()
        self._read_agent(obs)
        state = self._state()
        cost = self.make_cost(state)
        fs = self.planner.cfg.frameskip
        if self.execute_steps is None:  # at a block boundary: the plan's blocks from the next one on
            done = self.last_run - len(self.queue) // fs
            c = float(self._scores(shift_blocks(self.last_plan, done)[None], cost, state)[0])
        else:  # anywhere in a block: the steps queued that have not run, the part block first
            done = blocks_begun(self.queued - len(self.queue), fs)
            rest = torch.as_tensor(np.stack(self.queue), dtype=torch.float32, device=self.device)[None]
            c = float(self._step_scores(rest, cost, state)[0])
        self.commit_checks += 1
        self.check_latencies.append(time.perf_counter() - t0)
        if c < SUCCESS_COST:
            return True
        self.commit_aborts += 1
        self.last_run = done  # the replan's warm start shifts CEM's mean by the blocks that did run
        return False

    @torch.no_grad()
    def act(self, obs: dict) -> np.ndarray:
        pixels = obs["pixels"]
        if pixels.shape != (96, 96, 3):
            raise ValueError(f"obs['pixels'] must be (96, 96, 3) uint8, got {pixels.shape}")
        self.frames.append(pixels)
        if obs.get("agent_pos") is not None:
            self.agent_px.append(np.asarray(obs["agent_pos"], dtype=np.float64))
        fs = self.planner.cfg.frameskip
        every = fs if self.execute_steps is None else self.execute_steps
        if (self.verify_commit and self.committed and self.queue and (self.queued - len(self.queue)) % every == 0
                and not self._commitment_holds(obs)):
            self.queue = []
        if not self.queue:
            t0 = time.perf_counter()
            self._read_agent(obs)
            state = self._state()
            cost = self.make_cost(state)
            anchor, step_size = self._anchor_step(state)
            targets = self._targets(anchor, step_size)

            search = cost if self.search_cost is None else self.search_cost(cost)
            rep = self._rows(state, self.planner.cfg.samples, search)

            def rollout_cost(actions):  # the planner's samples are clamped to [-1, 1]: no per-call checks
                return self._evaluate(rep, search, chain_steps(actions, anchor, step_size, fs))

            mean = self.planner.warm_start(self.last_run)
            if self.graph_plan is not None:  # the whole search as one CUDA graph (same search, noise drawn at once)
                best = self.graph_plan(rep, search, mean, anchor, step_size)
            else:
                best = self.planner.plan(rollout_cost, mean)
            blocks = targets(best[None])[0]
            proposed = self.proposals(cost) if self.proposals is not None else None
            if proposed is not None and self.keep_plan and self.last_plan is not None:
                proposed = torch.cat([shift_blocks(self.last_plan, self.last_run)[None].to(proposed), proposed])
            run, self.committed = self.execute_blocks, False
            if proposed is not None:
                blocks, won, best = self._best_of(blocks, proposed.to(blocks), cost, state)
                if won and self.proposal_blocks is not None:
                    run = self.proposal_blocks
                if self.success_blocks is not None and best < SUCCESS_COST:
                    run, self.committed = max(run, self.success_blocks), True
            if self.device.type == "cuda":
                torch.cuda.synchronize()
            self.latencies.append(time.perf_counter() - t0)
            self.last_plan, self.last_state = blocks, state
            run = min(run, blocks.shape[0])  # success_blocks may ask for more blocks than the plan has
            self.last_run = run  # the next replan's warm start shifts CEM's mean by the blocks executed
            steps = blocks[:run].repeat_interleave(fs, 0)
            if self.execute_steps is not None and not self.committed:
                steps = steps[: self.execute_steps]
                self.last_run = min(run, blocks_begun(self.execute_steps, fs))  # the warm start drops them
            self.queue = list(steps.cpu().numpy())
            self.queued = len(self.queue)
        a_norm = self.queue.pop(0)
        self.actions.append(a_norm)
        return self.model.normalizer.unnormalize(a_norm.astype(np.float64)).clip(0.0, 512.0).astype(np.float32)
