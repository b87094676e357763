"""A planner's rollout cost, `cost(model.rollout(state, actions))`, or its whole search, recorded once and replayed as
a CUDA graph.

On a GPU one replan at the P1 size is 30 iterations x 25 imagined steps of many small kernels each.
Launched one at a time from Python, the GPU waits for the launches: 3.6 s per replan on an H100,
580 ms replayed as graphs (small preset, benchmarks/NOTES.md, 2026-12-14). A CUDA graph
records the kernels of one call and replays them with a single launch. What a graph reads lives
in static buffers: the candidate actions and every tensor of the start state and of the cost (goal
slots, goal pose, ...) are copied into them before each replay. A call with new shapes (another
history length, sample count, goal) records one more graph.

A cost that reads no imagination (`reads_imagination` False: P1's GoalStateCost, P2's TaskCost with agent and block
dynamics) is recorded as `cost(PlannedActions(actions))`, no state: one eager P1 iteration (300 candidates, 25 steps of
the block dynamics' geometry and MLP) is about 3,000 kernel launches.

`GraphedPlan` records all of a CEM/MPPI search (every iteration's sampling, rollout, cost and update) as one graph,
its noise drawn beforehand in one call (CEM.iterate), so a replan is one replay: between `GraphedRolloutCost`'s 30
replays per replan, each iteration still launches its sampling and elite update one kernel at a time.

Everything inside the call must stay on the device: no `.item()`, no host-to-device copies, no
input checks that wait for the GPU (hence `model.rollout`, and the per-device constants in
hclsm.geometry, hclsm.data.normalize and hclsm.planners.costs).
"""

from __future__ import annotations

import dataclasses
import warnings

import torch

from hclsm.planners.cem import chain_steps
from hclsm.planners.costs import PlannedActions


def _clone(obj, device: torch.device):
    """A copy of a dataclass tree whose tensors are fresh buffers on `device` (a cost's CPU constant, e.g.
    TaskCost's default goal pose, would otherwise be copied to the GPU inside the capture, which fails);
    modules and other values are shared."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device, copy=True)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.replace(obj, **{f.name: _clone(getattr(obj, f.name), device)
                                           for f in dataclasses.fields(obj) if f.init})
    return obj


def _tensors(obj) -> list[torch.Tensor | None]:
    """The tensors of a dataclass tree in field order (None where a tensor field is unset)."""
    if isinstance(obj, torch.Tensor) or obj is None:
        return [obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return [t for f in dataclasses.fields(obj) if f.init for t in _tensors(getattr(obj, f.name))]
    return []


def _settings(obj) -> tuple:
    """What a graph bakes in besides its tensors, over a dataclass tree in field order: plain values (GoalStateCost's
    success_margin, the agent dynamics' coefficients) and which modules it calls (their weights' addresses). Costs
    that differ in them must not share one graph."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return tuple(_settings(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init)
    if isinstance(obj, (tuple, list)):
        return tuple(_settings(v) for v in obj)
    if isinstance(obj, torch.nn.Module):
        return ("module", id(obj))
    return obj if isinstance(obj, (bool, int, float, str)) else ()


def reads_imagination(cost) -> bool:
    """Whether `cost` scores the world model's imagined trajectory (else PlannedActions: the actions alone)."""
    return getattr(cost, "reads_imagination", True)


def evaluate(model, state, cost, actions: torch.Tensor, step=None) -> torch.Tensor:
    """(K,) `cost` of (K, L, 2) actions: on model.rollout from `state` (K rows), or on the actions alone where the
    cost reads no imagination (then state may be None)."""
    if reads_imagination(cost):
        return cost(model.rollout(state, actions, step))
    return cost(PlannedActions(actions))


class _Recorded:
    """`fn(*trees)` recorded as a CUDA graph per distinct key (the trees' tensor shapes and dtypes, their types and
    `_settings`, and `extra`) and replayed with each call's tensors copied into the graph's buffers; a call whose
    capture fails runs `fn` eagerly from then on, with a warning. trees: tensors, None, or dataclass trees of them
    (LatentState, a cost). fn returns a tensor or a tuple of tensors, handed back as fresh copies."""

    def __init__(self, fn, warmup: int):
        self.fn, self.warmup = fn, warmup
        self.graphs: dict[tuple, tuple | None] = {}  # None: capture failed for this key, run eagerly
        self.sources: dict[tuple, list] = {}  # per graph, the tensors its buffers last received (skip re-copies)

    def __call__(self, *trees, extra: tuple = ()):
        live = [t for tree in trees for t in _tensors(tree)]
        key = (tuple(None if t is None else (tuple(t.shape), t.dtype) for t in live),
               tuple(type(t) for t in trees), tuple(_settings(t) for t in trees), extra)
        if key not in self.graphs:
            try:
                self.graphs[key] = self._record(trees)
            except RuntimeError as e:  # something in the call cannot be captured: run it eagerly from now on
                warnings.warn(f"CUDA graph capture failed ({str(e).splitlines()[0][:200]}); planning runs eagerly",
                              stacklevel=3)
                self.graphs[key] = None
        if self.graphs[key] is None:
            return self.fn(*trees)
        graph, static, out = self.graphs[key]
        # what each buffer last received, (tensor, its version): CEM's iterations pass one cost 30 times, and
        # copying an unchanged tensor again is a kernel launch for nothing (an in-place change bumps the version)
        last = self.sources.get(key, ())
        for i, (dst, src) in enumerate(zip(static, live, strict=True)):
            if dst is not None and not (i < len(last) and last[i][0] is src and last[i][1] == src._version):
                dst.copy_(src)
        self.sources[key] = [(t, None if t is None else t._version) for t in live]
        graph.replay()
        # the next replay overwrites `out`
        return tuple(o.clone() for o in out) if isinstance(out, tuple) else out.clone()

    def _record(self, trees):
        device = next(t for tree in trees for t in _tensors(tree) if t is not None).device
        copies = [_clone(tree, device) for tree in trees]
        static = [t for tree in copies for t in _tensors(tree)]
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):  # warm-up: lazy inits, compilation, allocator growth happen outside the capture
            for _ in range(self.warmup):
                self.fn(*copies)
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            out = self.fn(*copies)
        return graph, static, out


def _check_call(cost, tensor: torch.Tensor, what: str) -> None:
    if tensor.device.type != "cuda":
        raise ValueError(f"CUDA graphs need CUDA tensors; {what} are on {tensor.device}")
    if not dataclasses.is_dataclass(cost):
        # a graph bakes in the tensors it read; only a dataclass cost's tensors can be swapped per call
        raise TypeError(f"CUDA graphs need a dataclass cost (GoalCost, TaskCost, GoalStateCost); got "
                        f"{type(cost).__name__}")


class GraphedRolloutCost:
    """`__call__(state, cost, actions) -> (K,) costs`, the same values as `evaluate(model, state, cost, actions)`.

    state: LatentState with K rows (None, or ignored, for a cost that reads no imagination); cost: a dataclass cost
    (GoalCost, TaskCost, GoalStateCost), whose tensor fields are what changes between calls; actions: (K, L, 2) CUDA
    tensor. One graph per distinct set of shapes, kept for the object's lifetime (each holds its own memory pool).
    """

    def __init__(self, model, warmup: int = 2, step=None):
        """step: the model step to record (`model.compiled_step()`), else the model's eager one."""
        self.model, self.step = model, step
        self.recorded = _Recorded(lambda state, cost, actions: evaluate(model, state, cost, actions, step), warmup)

    @property
    def graphs(self) -> dict:
        return self.recorded.graphs

    def __call__(self, state, cost, actions: torch.Tensor) -> torch.Tensor:
        _check_call(cost, actions, "actions")
        return self.recorded(state if reads_imagination(cost) else None, cost, actions)


class GraphedPlan:
    """`__call__(state, cost, mean, anchor=None, step_size=None) -> (H, 2) best blocks`: the planner's whole search
    (CEM.iterate over planner.cfg.iterations draws of its generator, made in one call before the replay) as one CUDA
    graph, scoring each iteration's candidates by `evaluate(model, state, cost, actions)`. With anchor and step_size
    ((2,) normalised) the candidates are relative moves, mapped by `chain_steps` before the rollout and returned as
    drawn (as WorldModelMPC's relative targets). Sets planner.mean and planner.last_cost as planner.plan does."""

    def __init__(self, model, planner, warmup: int = 2, step=None):
        self.model, self.planner, self.step = model, planner, step
        self.recorded = _Recorded(self._search, warmup)

    @property
    def graphs(self) -> dict:
        return self.recorded.graphs

    def _search(self, state, cost, mean, noise, anchor, step_size):
        fs = self.planner.cfg.frameskip

        def rollout_cost(actions):  # (K, H * fs, 2), each block repeated fs times
            return evaluate(self.model, state, cost, chain_steps(actions, anchor, step_size, fs), self.step)

        return self.planner.iterate(rollout_cost, mean, noise)

    @torch.no_grad()
    def __call__(self, state, cost, mean: torch.Tensor, anchor: torch.Tensor | None = None,
                 step_size: torch.Tensor | None = None) -> torch.Tensor:
        _check_call(cost, mean, "the planner's mean")
        if (anchor is None) != (step_size is None):
            raise ValueError("relative targets need both anchor and step_size (or neither)")
        cfg = self.planner.cfg
        noise = self.planner.noise(tuple(mean.shape))
        best, best_cost, self.planner.mean = self.recorded(
            state if reads_imagination(cost) else None, cost, mean, noise, anchor, step_size,
            extra=(type(self.planner), tuple(sorted(dataclasses.asdict(cfg).items()))))
        self.planner.last_cost = float(best_cost)
        return best
