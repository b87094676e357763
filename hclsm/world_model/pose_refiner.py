"""A pose refiner: one 96x96 frame and a guess of the block's pose -> a better guess, a few times over.

Why: P2 succeeds at 95% coverage, and at the goal a 2 px shift of the T costs 4-5% of it, 3 px 6-8% and 1 deg
3% (the T's area is 6,300 px^2, its outline 540 px). The state reader (hclsm.world_model.state_reader)
reads the block 3.0 px and 3.4 deg off on val20. On P2 seeds 1000-1004, the CPU default planner with the
simulator's true present pose in place of the reader's solved 2 of 5 at 0.957 avg max reward; with the
reader, 1 of 5 at 0.72 (`python benchmarks/p2_state_ablation.py --true-reading`, 2026-12-15, CPU). The refined
reading is 0.67 px and 0.14 deg off (median) on val20.

How: the frame is resampled (`F.grid_sample`, bilinear) on a grid fixed in the *guessed* block frame, so
that a correct guess always shows the T in the same place and at the same angle; a small CNN reads, from
that view, where the T really is relative to the guess: (dx, dy) in the guessed frame and d-angle. Each
step is a regression from a canonical view, the same problem wherever the block lies, and the steps are
repeated (`iterations`) since each guess is closer than the last. Trained by
`python -m hclsm.training.fit_pose_refiner` on frames with their recorded poses, the guesses drawn around
the truth at several scales.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from hclsm.geometry import from_block_frame, to_block_frame, turned_about_centroid, wrap_angle
from hclsm.world_model.state_reader import conv_stage, frames_in_unit_range

FORMAT = "hclsm-pose-refiner-v1"
DEFAULT_POSE_REFINER = Path(__file__).resolve().parents[2] / "checkpoints" / "pose_refiner.pt"
WORLD_PX = 512.0  # gym_pusht's table; the frame's column is x, its row y, pixel i covering [i, i + 1) * 512 / 96
POS_UNIT, ANGLE_UNIT = 10.0, 0.1  # the network's outputs are (dx, dy) / 10 px and d-angle / 0.1 rad


@dataclass
class PoseRefinerConfig:
    view: int = 64  # the resampled view is view x view samples
    # the view covers the T (block frame: x in [-60, 60], y in [0, 120]) and this much around it, px
    margin_px: float = 28.0
    width: int = 32  # channels of the first conv stage (then 2x, 4x)
    hidden: int = 256
    iterations: int = 3  # refinement steps in `refine`


class PoseRefiner(nn.Module):
    """forward(frames (B, 3, 96, 96), guess (B, 3) px/rad) -> (B, 3) the correction in the network's units;
    `step` applies one, `refine` several."""

    def __init__(self, cfg: PoseRefinerConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or PoseRefinerConfig()
        w = cfg.width
        self.features = nn.Sequential(*conv_stage(3, w), *conv_stage(w, 2 * w), *conv_stage(2 * w, 4 * w))
        side = cfg.view // 8
        # the view is canonical, so where a feature sits says where the T is: a dense layer keeps that
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(4 * w * side * side, cfg.hidden), nn.GELU(),
                                  nn.Linear(cfg.hidden, 3))
        nn.init.zeros_(self.head[-1].weight)  # starts as the identity: the guess is kept
        nn.init.zeros_(self.head[-1].bias)
        half = 60.0 + cfg.margin_px
        xs = torch.linspace(-half, half, cfg.view)
        ys = torch.linspace(60.0 - half, 60.0 + half, cfg.view)  # the T's extent is centred at y = 60
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        self.register_buffer("local_grid", torch.stack([gx, gy], -1).reshape(-1, 2), persistent=False)

    def view(self, frames: torch.Tensor, guess: torch.Tensor) -> torch.Tensor:
        """frames (B, 3, 96, 96) uint8 or float in [0, 1], guess (B, 3) px/rad -> (B, 3, view, view): the frame
        resampled on the grid fixed in the guessed block frame."""
        x = frames_in_unit_range(frames)
        if guess.shape != (frames.shape[0], 3):
            raise ValueError(f"guess must be ({frames.shape[0]}, 3) block poses (x px, y px, angle rad); "
                             f"got {tuple(guess.shape)}")
        world = from_block_frame(guess.float(), self.local_grid)  # (B, S*S, 2) px
        grid = (world / (WORLD_PX / 2) - 1.0).reshape(-1, self.cfg.view, self.cfg.view, 2)
        return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)

    def forward(self, frames: torch.Tensor, guess: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(self.view(frames, guess)))

    def step(self, frames: torch.Tensor, guess: torch.Tensor) -> torch.Tensor:
        """One refinement: (B, 3) px/rad -> (B, 3) px/rad, the correction turned from the guessed frame."""
        out = self(frames, guess)
        xy = from_block_frame(guess.float(), out[:, None, :2] * POS_UNIT)[:, 0]
        return torch.cat([xy, guess[:, 2:].float() + out[:, 2:] * ANGLE_UNIT], -1)

    @torch.no_grad()
    def refine(self, frames: torch.Tensor, guess: torch.Tensor, iterations: int | None = None) -> torch.Tensor:
        """`iterations` (default cfg.iterations) refinement steps from guess (B, 3) -> (B, 3) px/rad."""
        for _ in range(self.cfg.iterations if iterations is None else iterations):
            guess = self.step(frames, guess)
        return guess


def correction_target(guess: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """What `forward` should output for guess and true poses (B, 3) px/rad: the true pose relative to the guess,
    (dx, dy) in the guessed frame / POS_UNIT and the wrapped d-angle / ANGLE_UNIT."""
    local = to_block_frame(guess, true[:, None, :2])[:, 0]
    return torch.cat([local / POS_UNIT, wrap_angle(true[:, 2:] - guess[:, 2:]) / ANGLE_UNIT], -1).float()


class RefinedReader:
    """A state reader whose block pose is refined: `read` has StateReader.read's signature and returns the
    reader's agent position and the refiner's pose, started from the reader's.

    turns > 1: the refinement also starts from the reader's pose turned by 360 / turns deg, 2 x that, ... about the
    T's centroid, and the refined pose kept is the one the refiner would then move least (the norm of its next
    correction, in its output units: 10 px, 0.1 rad). Why: with the T in a corner of the table the reader can be a
    quarter turn off (P1 held-out pair 41's goal image: 62 px and 109 deg after refining), which the refiner, trained
    on guesses up to about 15 deg off, cannot undo; started from the right quarter it settles there (0.9 px, 0.2 deg),
    and from a wrong one it keeps asking to move (`benchmarks/p1_goal_reading.py`, `benchmarks/pose_reading_turns.py`).
    It does not always pick right: a T at a wall can still be read a quarter turn off (pose_reading_turns.py)."""

    def __init__(self, reader, refiner: PoseRefiner, iterations: int | None = None, turns: int = 1):
        if turns < 1:
            raise ValueError(f"turns must be >= 1 (1: the reader's pose only), got {turns}")
        self.reader, self.refiner, self.iterations, self.turns = reader, refiner, iterations, turns

    @torch.no_grad()
    def read(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        agent, pose = self.reader.read(frames)
        if self.turns == 1:
            return agent, self.refiner.refine(frames, pose, self.iterations)
        B, K = pose.shape[0], self.turns
        turns = torch.arange(K, dtype=pose.dtype, device=pose.device) * (2 * torch.pi / K)  # (K,)
        guesses = turned_about_centroid(pose[:, None].expand(B, K, 3), turns[None, :, None]).reshape(B * K, 3)
        many = frames.repeat_interleave(K, 0)
        refined = self.refiner.refine(many, guesses, self.iterations)
        residual = self.refiner(many, refined).norm(dim=-1).reshape(B, K)
        best = residual.argmin(1)
        return agent, refined.reshape(B, K, 3)[torch.arange(B, device=pose.device), best]


def save_pose_refiner(model: PoseRefiner, path: str | Path, record: dict) -> None:
    """Weights stored as fp16 (the dense head is 2.1 M of the 2.4 M parameters: 4.8 MB, not 9.5); loading casts
    them back to fp32, a relative change of 1e-3 at most."""
    from hclsm.training.checkpoint import save_fitted

    save_fitted(model, path, FORMAT, record, half=True)


def load_pose_refiner(path: str | Path | None = None, device: str | torch.device = "cpu") -> PoseRefiner:
    """The model a `fit_pose_refiner` file holds (default: the shipped checkpoints/pose_refiner.pt), in eval mode."""
    from hclsm.training.checkpoint import load_fitted

    return load_fitted(path or DEFAULT_POSE_REFINER, FORMAT, "pose refiner",
                       "fit one with `python -m hclsm.training.fit_pose_refiner`",
                       lambda **cfg: PoseRefiner(PoseRefinerConfig(**cfg)), device)
