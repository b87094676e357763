"""The block's motion under the agent's pushes, learned from a dataset's states (contact dynamics).

gym_pusht's T is quasi-static: its pymunk space has damping 0 (the fraction of a body's velocity kept per
second), so the T keeps no velocity between steps (val20's recorded block speed is below 1 px/s on 59% of
steps), and its next pose is a function of its pose and of the agent's motion over the step.

This module learns that function. An MLP in the block's own frame maps the agent's positions at t-1, t,
t+1, its action target at t, and the T's points nearest the agent, to the block's displacement over the
step. The displacement is zero unless the agent comes within `contact_px` of the T: it cannot move a block
it does not touch. In the block frame one push is the same function wherever on the table it happens, except
against a wall: gym_pusht's walls stop the T, and the kinematic agent can also push it through them (P1 goals
with the block beyond the table's edge exist). With `walls=True` the network also sees the two nearest walls in
the block frame (`wall_inputs`).

Planners pair it with the agent dynamics (hclsm.world_model.agent_dynamics: the agent's exact path under
the imagined actions) and the state reader (the present block pose): `BlockPath` is what the costs call.
It stands beside the slot world model, whose imagined pushes it replaces in the costs when given
(`agents/plan_pusht.py --block-dynamics`); the slots still encode the goal image for the slot term.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn

from hclsm import aoti
from hclsm.geometry import (
    WALL_HIGH,
    WALL_LOW,
    from_block_frame,
    tee_distance,
    tee_keypoints,
    tee_nearest,
    to_block_frame,
)

FORMAT = "hclsm-block-dynamics-v1"
DEFAULT_BLOCK_DYNAMICS = Path(__file__).resolve().parents[2] / "checkpoints" / "block_dynamics.pt"
# P2's default: three fits (seeds 0, 1, 2) on that fit's data plus P2 agent episodes and near-goal pushes, scored by
# their worst (EnsemblePath; checkpoints/MODEL_CARD.md, session 16). Session 15's ensemble (that fit and two more of
# its recipe) is kept beside its results in benchmarks/results/default_2026-12-17/p2_session15/
DEFAULT_ENSEMBLE = tuple(DEFAULT_BLOCK_DYNAMICS.with_name(f"block_dynamics_finepush_s{i}.pt") for i in range(3))
UNIT_PX = 60.0  # half the T's bar: positions and displacements are learned in these units, angles as arc at this radius


@dataclass
class BlockDynamicsConfig:
    hidden: int = 256
    layers: int = 3
    # the agent's centre within this of the T's surface at t, t+1 or between them: the step may move the block.
    # The agent's radius is 15 px; the margin covers a corner the segment p_t -> p_t+1 cuts
    contact_px: float = 22.0
    # the two nearest walls as inputs (their normals and the T's corners' clearances to them, in the block frame).
    # Why: 30% of val20 / val20b's pushed steps have the T within 3 px of a wall or through it, and there the
    # wall-blind fit was 5.6 px off against 2.1 elsewhere (session 28). False: files fitted before keep 14 inputs
    walls: bool = False
    # how near (px) a wall must come to show in the inputs: beyond it a wall's normal is 0 and the clearances are
    # clipped, so there the network sees what it sees mid-table (session 28 measured 90; see MODEL_CARD.md)
    wall_range_px: float = 90.0


def _first_line(e: Exception) -> str:
    """"Type: the first line of the message" (at most 200 characters), for a one-line warning."""
    return f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"


class BlockDynamics(nn.Module):
    """next block pose = block + R(angle) * mlp(agent motion in the block frame) * contact, per env step."""

    def __init__(self, cfg: BlockDynamicsConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or BlockDynamicsConfig()
        # 4 points, 2 nearest T points and distances; with walls, 2 x (normal + 8 corner clearances)
        dims = [14 + 20 * cfg.walls] + [cfg.hidden] * cfg.layers
        layers: list[nn.Module] = []
        for i, o in zip(dims[:-1], dims[1:], strict=True):
            layers += [nn.Linear(i, o), nn.SiLU()]
        self.mlp = nn.Sequential(*layers, nn.Linear(dims[-1], 3))
        nn.init.zeros_(self.mlp[-1].weight)  # starts as copy-last: the block stays where it is
        nn.init.zeros_(self.mlp[-1].bias)
        self._step = self.forward  # what rollout calls per env step: forward, or its torch.compile (compile_step)

    def compile_step(self, backend: str = "inductor") -> BlockDynamics:
        """Roll out with a torch.compile'd step (the same function). Why: one eager step is about 120 small
        kernels (the T geometry, then the MLP), so on a GPU a 300-candidate, 25-step rollout waits on launches;
        compiled, the geometry fuses into a few kernels. The first call of each shape compiles (seconds); where compiling
        fails (no C compiler, no working Triton), the rollout warns once and runs eagerly."""
        compiled = torch.compile(self.forward, backend=backend, dynamic=True)  # one compile for every K > 1

        def step(*args):
            try:
                return compiled(*args)
            except Exception as e:  # no working compiler here (inductor needs a C compiler, Triton on a GPU)
                warnings.warn(f"torch.compile of the block dynamics' step failed ({_first_line(e)}); rolling out "
                              "eagerly", stacklevel=2)
                self._step = self.forward  # an error of the step itself is raised again here
                return self.forward(*args)

        self._step = step
        return self

    def aoti_step(self, batch: int, cache: str | Path | None = None) -> BlockDynamics:
        """Roll out batches of `batch` rows with an AOTInductor package of the step (`hclsm.aoti`; rows of any other
        batch size step eagerly). Why, on a CPU: at the P1 planner's 300 candidates one eager step is about 2.5 ms
        of small ops, the package about 1.0 ms, and torch.compile's guards leave it 1.0-2.0 ms (session 31, this
        project's CPU). Built at the first step of that size (about 40 s there), then cached in `cache` (default
        `hclsm.aoti.default_aoti_cache()`), so later processes load it. Where the build fails (no C++ compiler),
        the rollout warns once and steps eagerly."""
        if batch < 1:
            raise ValueError(f"aoti_step batch must be >= 1 (the planner's sample count), got {batch}")
        where = Path(cache) if cache is not None else aoti.default_aoti_cache()
        package = None

        def step(*args):
            nonlocal package
            if args[0].shape[0] != batch:
                return self.forward(*args)
            if package is None:
                try:
                    package = aoti.aoti_package(self, args, where, f"block_dynamics_{batch}")
                except Exception as e:  # no working C++ compiler here: the step itself is not at fault
                    warnings.warn(f"AOTInductor build of the block dynamics' step failed ({_first_line(e)}); "
                                  "rolling out eagerly", stacklevel=2)
                    self._step = self.forward
                    return self.forward(*args)
            return package(*args)

        self._step = step
        return self

    def _inputs(self, block, p_prev, p_now, p_next, action) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., 3) block pose px; (..., 2) agent at t-1, t, t+1 and the action target at t, px -> the network's
        input (..., 14) and (...,) bool: the agent comes within contact_px of the T at t, t+1 or half-way."""
        pts = torch.stack([p_prev, p_now, p_next, action, (p_now + p_next) / 2], -2)
        local = to_block_frame(block, pts)  # (..., 5, 2) px
        # where the agent meets the T decides the push; the network gets it, not only raw coordinates
        near, dist = tee_nearest(local[..., 1:3, :])  # (..., 2, 2), (..., 2) at t and t+1
        touching = torch.minimum(dist.amin(-1), tee_distance(local[..., 4, :])) < self.cfg.contact_px
        x = torch.cat([local[..., :4, :].flatten(-2), near.flatten(-2), dist], -1) / UNIT_PX
        return (torch.cat([x, wall_inputs(block, self.cfg.wall_range_px)], -1) if self.cfg.walls else x), touching

    def contact(self, block, p_prev, p_now, p_next, action) -> torch.Tensor:
        """(...,) bool: the step may move the block (arguments as forward's)."""
        return self._inputs(block, p_prev, p_now, p_next, action)[1]

    def forward(self, block, p_prev, p_now, p_next, action) -> torch.Tensor:
        """One env step: (..., 3) block pose px; (..., 2) agent at t-1, t, t+1 and the action target at t, px ->
        (..., 3) the next pose: the network's displacement (dx, dy) px and d-angle rad, turned from the block's
        frame to the world's, where the agent touches the T, else none."""
        x, touching = self._inputs(block, p_prev, p_now, p_next, action)
        out = self.mlp(x)
        xy = from_block_frame(block, out[..., None, :2] * UNIT_PX)[..., 0, :]  # block xy + the turned displacement
        step = torch.cat([xy, block[..., 2:] + out[..., 2:]], -1)
        return torch.where(touching[..., None], step, block)

    def rollout(self, block_now: torch.Tensor, p_prev: torch.Tensor, p_now: torch.Tensor, path: torch.Tensor,
                actions: torch.Tensor) -> torch.Tensor:
        """block_now (3,) or (K, 3); p_prev, p_now (2,) px (the agent's last two positions); path (K, H, 2) px the
        agent after each action; actions (K, H, 2) px -> (K, H, 3) block poses after each action."""
        K = path.shape[0]
        # every step's inputs fresh contiguous (K, n) tensors, not views: a compiled step (compile_step) guards on
        # strides and on a view's base, so slices of path would recompile it at the first steps and at every new K
        def fresh(v):  # contiguous strides even where K = 1 (a plain clone keeps a size-1 row's stride)
            return v.clone(memory_format=torch.contiguous_format)

        b, q, p = (fresh(v.expand(K, v.shape[-1])) for v in (block_now, p_prev, p_now))
        out = []
        for h in range(path.shape[1]):  # H is a few tens of env steps
            nxt = fresh(path[:, h])
            b = self._step(b, q, p, nxt, fresh(actions[:, h]))
            q, p = p, nxt
            out.append(b)
        return torch.stack(out, 1)


def _corner_clearances(block: torch.Tensor) -> torch.Tensor:
    """(..., 3) block pose px -> (..., 4, 8): each T corner's distance (px) to the face of the walls x = low,
    x = high, y = low, y = high; negative where the corner is through the wall."""
    kp = tee_keypoints(block)  # (..., 8, 2) world px
    return torch.stack([kp[..., 0] - WALL_LOW, WALL_HIGH - kp[..., 0], kp[..., 1] - WALL_LOW, WALL_HIGH - kp[..., 1]], -2)


def wall_clearance(block: torch.Tensor) -> torch.Tensor:
    """(..., 3) block pose px -> (...,) the T's clearance to the nearest wall, px (negative: through it)."""
    return _corner_clearances(block).amin((-2, -1))


def wall_inputs(block: torch.Tensor, range_px: float = BlockDynamicsConfig.wall_range_px) -> torch.Tensor:
    """(..., 3) block pose px -> (..., 20): for the two walls nearest the T, nearest first, the wall's inward normal
    in the block frame (2), scaled from 1 at the wall to 0 at range_px from it, and the clearance of each of the T's 8
    corners to its face (8; negative: through it), in UNIT_PX, clipped to +-range_px. In the block frame, like the
    other inputs, so that one push against a wall is the same function whichever wall it is."""
    clear = _corner_clearances(block)  # (..., 4 walls, 8 corners)
    near_clear, nearest = clear.amin(-1).topk(2, dim=-1, largest=False)  # (..., 2) each
    clear = clear.gather(-2, nearest[..., None].expand(*nearest.shape, 8)).clamp(-range_px, range_px)
    # a wall's normal fades to 0 as the T moves range_px away from it: far from every wall the inputs are constant
    # (without the fade, which wall is "nearest" would jump about mid-table)
    weight = (1.0 - near_clear / range_px).clamp(0.0, 1.0)[..., None]  # (..., 2, 1)
    # inward normals of the walls x = low, x = high, y = low, y = high, turned into the block frame
    c, s = torch.cos(block[..., 2:3]), torch.sin(block[..., 2:3])
    normals = torch.stack([torch.cat([c, -s], -1), torch.cat([-c, s], -1),
                           torch.cat([s, c], -1), torch.cat([-s, -c], -1)], -2)  # (..., 4, 2)
    normals = normals.gather(-2, nearest[..., None].expand(*nearest.shape, 2)) * weight
    return torch.cat([normals.flatten(-2), clear.flatten(-2) / UNIT_PX], -1)


@dataclass
class BlockPath:
    """What the costs take as `block_path`: agent path (K, H, 2) px and actions (K, H, 2) px -> (K, H, 3) px block
    poses, rolled from one present (block_now (3,) px, the agent's p_prev, p_now (2,) px). A dataclass of tensors,
    like hclsm.world_model.agent_dynamics.AgentPath, so a CUDA graph reads each replan's present."""

    dynamics: BlockDynamics
    block_now: torch.Tensor
    p_prev: torch.Tensor
    p_now: torch.Tensor

    def __call__(self, path: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.dynamics.rollout(self.block_now, self.p_prev, self.p_now, path, actions)


@dataclass
class EnsemblePath:
    """BlockPath over several fits of the block dynamics: agent path (K, H, 2) px and actions (K, H, 2) px ->
    (M, K, H, 3) px block poses, one set per member, all rolled from the same present. TaskCost scores each
    member's poses and keeps the worst (a plan counts as good only if every fit predicts it is), so that a
    planner that searches many candidates is not drawn to one fit's errors."""

    members: tuple[BlockDynamics, ...]
    block_now: torch.Tensor
    p_prev: torch.Tensor
    p_now: torch.Tensor

    def __call__(self, path: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return torch.stack([m.rollout(self.block_now, self.p_prev, self.p_now, path, actions) for m in self.members])


def save_block_dynamics(model: BlockDynamics, path: str | Path, record: dict) -> None:
    from hclsm.training.checkpoint import save_fitted  # temp file, then rename

    save_fitted(model, path, FORMAT, record)


def load_block_dynamics(path: str | Path | None = None, device: str | torch.device = "cpu") -> BlockDynamics:
    """The model a `fit_block_dynamics` file holds (default: the shipped checkpoints/block_dynamics.pt), in eval mode."""
    from hclsm.training.checkpoint import load_fitted

    return load_fitted(path or DEFAULT_BLOCK_DYNAMICS, FORMAT, "block-dynamics",
                       "fit one with `python -m hclsm.training.fit_block_dynamics`",
                       lambda **cfg: BlockDynamics(BlockDynamicsConfig(**cfg)), device)
