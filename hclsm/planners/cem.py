"""Cross-entropy method over action blocks in normalised action space [-1, 1]^2.

The planner knows nothing of models: it calls `cost(actions)` with (K, H * frameskip, 2)
candidate sequences (each of the H blocks repeated `frameskip` times) and gets (K,) costs
back, so one call evaluates every candidate of an iteration in one batch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

Cost = Callable[[torch.Tensor], torch.Tensor]


@dataclass
class PlannerConfig:
    samples: int = 300
    iterations: int = 30
    elites: int = 30
    horizon: int = 5  # action blocks
    frameskip: int = 5  # env steps per block
    init_std: float = 0.5
    min_std: float = 0.02
    temperature: float = 0.1  # MPPI only
    seed: int = 0

    def __post_init__(self):
        for k in ("samples", "iterations", "horizon", "frameskip"):
            if getattr(self, k) < 1:
                raise ValueError(f"planner {k} must be >= 1, got {getattr(self, k)}")
        if not (self.init_std > 0 and self.min_std > 0):  # also refuses NaN
            raise ValueError(f"planner init_std and min_std must be > 0, got {self.init_std} and {self.min_std}")
        if not 1 <= self.elites <= self.samples:
            raise ValueError(f"elites must be in [1, samples={self.samples}], got {self.elites}")


def episode_seed(seed: int, episode: int) -> int:
    """A 63-bit seed mixed from (planner seed, episode): distinct episodes get unrelated streams."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(2, np.uint64)[0] >> np.uint64(1))


def shift_blocks(blocks: torch.Tensor, executed: int) -> torch.Tensor:
    """(H, 2) plan -> the (H, 2) plan left after `executed` blocks ran, its last block repeated to fill H
    (TD-MPC2's warm start); executed >= H: the last block held throughout."""
    H = blocks.shape[0]
    rest = blocks[min(executed, H - 1):]
    return torch.cat([rest, rest[-1:].expand(H - rest.shape[0], *blocks.shape[1:])])


def chain_blocks(deltas: torch.Tensor, anchor: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """Relative plans -> absolute targets: deltas (K, H, 2) in [-1, 1], anchor (2,) and step (2,) in normalised
    action units -> (K, H, 2) targets, each block's = the previous one's + delta * step, kept on the table
    ([-1, 1]) at every block, so a move back from the edge moves. Block h moves the target at most `step`
    from block h-1's, as the data's policies do (hclsm.data.policies.max_step)."""
    out, t = [], anchor.expand(deltas.shape[0], 2)
    for h in range(deltas.shape[1]):  # H is a handful of blocks
        t = (t + deltas[:, h] * step).clamp(-1.0, 1.0)
        out.append(t)
    return torch.stack(out, 1)


def expand_blocks(blocks: torch.Tensor, frameskip: int) -> torch.Tensor:
    """(K, H, 2) blocks -> (K, H * frameskip, 2) per-step actions."""
    return blocks.repeat_interleave(frameskip, dim=1)


def chain_steps(actions: torch.Tensor, anchor: torch.Tensor | None, step: torch.Tensor | None,
                frameskip: int) -> torch.Tensor:
    """(K, H * frameskip, 2) per-step actions whose blocks are relative moves -> the absolute per-step targets
    (`chain_blocks` of each block from `anchor`, repeated frameskip times); the actions as they are without an anchor
    (absolute targets)."""
    if anchor is None:
        return actions
    return expand_blocks(chain_blocks(actions[:, ::frameskip], anchor, step), frameskip)


class CEM:
    """plan(cost, mean) -> (H, 2) best block sequence; keeps its last mean for warm starts."""

    def __init__(self, cfg: PlannerConfig | None = None, device: str | torch.device = "cpu"):
        self.cfg = cfg or PlannerConfig()
        self.device = torch.device(device)
        self.gen = torch.Generator(device=self.device).manual_seed(self.cfg.seed)
        self.mean: torch.Tensor | None = None

    def reset(self, episode: int | None = None) -> None:
        """Forget the warm start. episode: also reseed the sampling noise from (cfg.seed, episode), so an
        episode plans the same whatever ran before it in this process (P2 split over processes, a rerun of
        one seed)."""
        self.mean = None
        if episode is not None:
            self.gen.manual_seed(episode_seed(self.cfg.seed, episode))

    def warm_start(self, executed_blocks: int = 1) -> torch.Tensor:
        """Previous mean shifted by the executed blocks, the tail repeated (TD-MPC2 style); zeros before the
        first plan or once every block of it ran."""
        if self.mean is None or executed_blocks >= self.cfg.horizon:
            return torch.zeros(self.cfg.horizon, 2, device=self.device)
        return shift_blocks(self.mean, executed_blocks)

    def _candidates(self, mean: torch.Tensor, std: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """(K, H, 2) candidates from (K, H, 2) standard-normal noise, clamped to the bounds."""
        a = (mean + std * noise).clamp(-1.0, 1.0)
        a[0] = mean.clamp(-1.0, 1.0)  # the current mean is always a candidate
        return a

    def _update(self, a: torch.Tensor, costs: torch.Tensor, mean: torch.Tensor, std: torch.Tensor):
        elite = a[costs.topk(self.cfg.elites, largest=False).indices]
        return elite.mean(0), elite.std(0, unbiased=False).clamp_min(self.cfg.min_std)

    def iterate(self, cost: Cost, mean: torch.Tensor, noise) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The search from `mean` (H, 2): one iteration per item of `noise` ((K, H, 2) standard-normal draws) ->
        (best candidate (H, 2), its cost (), the final mean (H, 2)). Everything stays on the device, with no
        random draws inside: on a GPU the whole search can be recorded as one CUDA graph (cuda_graph.GraphedPlan)."""
        std = torch.full_like(mean, self.cfg.init_std)
        # the best candidate so far stays on the device: no per-iteration wait for the GPU
        best, best_cost = mean.clone(), torch.full((), float("inf"), device=mean.device)
        for eps in noise:
            a = self._candidates(mean, std, eps)
            c = cost(expand_blocks(a, self.cfg.frameskip)).float()
            c = torch.where(torch.isfinite(c), c, torch.full_like(c, float("inf")))
            # index_select, not c[i]: indexing with a 0-d tensor reads it on the host (a GPU sync per iteration,
            # and no CUDA graph can record it)
            i = c.argmin().view(1)
            c_best, a_best = c.index_select(0, i)[0], a.index_select(0, i)[0]
            better = c_best < best_cost
            best = torch.where(better, a_best, best)
            best_cost = torch.where(better, c_best, best_cost)
            mean, std = self._update(a, c, mean, std)
        return best, best_cost, mean

    def noise(self, shape: tuple[int, ...], iterations: int | None = None) -> torch.Tensor:
        """(iterations, samples, *shape) standard-normal draws from the planner's generator, in one call."""
        n = self.cfg.iterations if iterations is None else iterations
        return torch.randn(n, self.cfg.samples, *shape, generator=self.gen, device=self.device)

    def _draws(self, shape: tuple[int, ...]):
        """One (samples, *shape) draw per iteration, each made when the iteration comes (the CPU's stream)."""
        for _ in range(self.cfg.iterations):
            yield torch.randn(self.cfg.samples, *shape, generator=self.gen, device=self.device)

    @torch.no_grad()
    def plan(self, cost: Cost, mean: torch.Tensor | None = None) -> torch.Tensor:
        mean = self.warm_start() if mean is None else mean.to(self.device)
        best, best_cost, self.mean = self.iterate(cost, mean, self._draws(tuple(mean.shape)))
        self.last_cost = float(best_cost)
        return best
