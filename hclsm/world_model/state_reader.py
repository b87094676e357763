"""A state reader: one 96x96 frame -> agent position and block pose, for goal images and the present frame.

The world model's heads read these quantities from pooled slots, and on val20 frames they are 13 px
(agent), 14 px (block) and 15 deg off; on P1's goal images 16 px, 16 px and 19 deg, so that only 19
of the 50 P1 goals, read by the heads, would themselves pass P1's success test (`python
benchmarks/p1_goal_reading.py`, 2026-12-15, CPU). Refitting those heads, or an attention readout
over the same slots, does not get below 13 px on held-out frames: the slots do not hold the
positions more precisely. This reader looks at the pixels instead: a few convolutions to a 24 x 24
map, K spatial-softmax keypoints (each an expected (x, y) over the map, sub-cell precise), and an
MLP from the keypoints and pooled features to the state. It is trained on the offline dataset's
own labels (`observation.state`-style agent xy and `observation.environment_state` block pose) by
`python -m hclsm.training.fit_reader`; planners use it to read the goal and to correct the heads'
error on the present frame, never on imagined states (it needs pixels). The shipped one
(checkpoints/state_reader.pt, trained on 36,000 frames on a CPU) is 3.5 px (agent), 3.0 px (block)
and 3.4 deg off on val20 frames, and 47 of the 50 P1 goals it reads pass the success test.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from hclsm.world_model.losses import pose_target

FORMAT = "hclsm-state-reader-v1"
DEFAULT_READER = Path(__file__).resolve().parents[2] / "checkpoints" / "state_reader.pt"


@dataclass
class StateReaderConfig:
    width: int = 32  # channels of the first stage (the second has twice as many)
    keypoints: int = 16  # spatial-softmax channels
    hidden: int = 256  # MLP width


def conv_stage(cin: int, cout: int) -> list[nn.Module]:
    """A stride-2 conv + a 3x3 conv, each GroupNorm + GELU: halves the resolution."""
    return [nn.Conv2d(cin, cout, 3, 2, 1), nn.GroupNorm(4, cout), nn.GELU(),
            nn.Conv2d(cout, cout, 3, 1, 1), nn.GroupNorm(4, cout), nn.GELU()]


def frames_in_unit_range(frames: torch.Tensor) -> torch.Tensor:
    """(B, 3, 96, 96) uint8 or float in [0, 1] -> float in [0, 1]; ValueError naming the shape otherwise."""
    if frames.dim() != 4 or tuple(frames.shape[1:]) != (3, 96, 96):
        hint = " (channels last? use frames.permute(0, 3, 1, 2))" if frames.dim() == 4 and frames.shape[-1] == 3 else ""
        raise ValueError(f"frames must be (B, 3, 96, 96); got {tuple(frames.shape)}{hint}")
    return frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()


class StateReader(nn.Module):
    """frames (B, 3, 96, 96) uint8 or float in [0, 1] -> (B, 6): agent (x, y) and block (x, y) as px / 256 - 1,
    block (cos, sin) of its angle. `read` returns them as px and radians."""

    def __init__(self, cfg: StateReaderConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or StateReaderConfig()
        w = cfg.width
        self.features = nn.Sequential(*conv_stage(3, w), *conv_stage(w, 2 * w), nn.Conv2d(2 * w, 2 * w, 3, 1, 1), nn.GELU())
        self.keypoint_logits = nn.Conv2d(2 * w, cfg.keypoints, 1)
        grid = torch.linspace(-1, 1, 24)
        ys, xs = torch.meshgrid(grid, grid, indexing="ij")
        self.register_buffer("grid_x", xs.reshape(-1), persistent=False)
        self.register_buffer("grid_y", ys.reshape(-1), persistent=False)
        self.head = nn.Sequential(nn.Linear(3 * cfg.keypoints + 2 * w, cfg.hidden), nn.GELU(), nn.Linear(cfg.hidden, 6))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        f = self.features(frames_in_unit_range(frames))  # (B, 2w, 24, 24)
        p = self.keypoint_logits(f).flatten(2).softmax(-1)  # (B, K, 576): where each keypoint sits
        kx, ky = p @ self.grid_x, p @ self.grid_y  # (B, K) expected positions, finer than the 24-cell grid
        return self.head(torch.cat([kx, ky, p.amax(-1), f.mean((2, 3))], -1))

    @torch.no_grad()
    def read(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """frames (B, 3, 96, 96) -> agent (B, 2) px, block pose (B, 3) = (x px, y px, angle rad)."""
        out = self(frames)
        xy = (out[:, :4] + 1.0) * 256.0
        return xy[:, :2], torch.cat([xy[:, 2:4], torch.atan2(out[:, 5], out[:, 4])[:, None]], -1)


class ViewGatedReader:
    """Two state readers, one fit with the T partly off the table: `read` has StateReader.read's signature and
    returns `main`'s reading, but for the frames where `off_table` reads a T less than `in_view` of whose area is in
    the image, whose block pose it takes from `off_table`. Every other frame reads exactly as `main`: of val20's and
    val20b's frames with the whole T in view, 3 of 2,325 and 3 of 2,207 are gated with session 51's off-table reader.

    Why: the shipped reader, fit on frames with the whole T in view, reads a T with 50-80% of it in view 44 px and
    82 deg off, and one fine-tuned with such frames 12 px and 7 deg (2.0 px and 1.6 deg after the pose refiner), but
    it reads in-view T less well (3.6 px against 2.1 before the refiner; `benchmarks/reader_in_view.py`, session 51)."""

    def __init__(self, main: StateReader, off_table: StateReader, in_view: float = 0.97):
        if not 0.0 < in_view <= 1.0:
            raise ValueError(f"in_view must be in (0, 1], got {in_view}")
        self.main, self.off_table, self.in_view = main, off_table, in_view

    @torch.no_grad()
    def read(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        from hclsm.geometry import tee_in_view

        agent, pose = self.main.read(frames)
        _, other = self.off_table.read(frames)
        off = torch.tensor([tee_in_view(p) < self.in_view for p in other.double().cpu().numpy()], device=pose.device)
        return agent, torch.where(off[:, None], other, pose)


def reader_targets(agent_px: torch.Tensor, env_state: torch.Tensor) -> torch.Tensor:
    """agent (..., 2) px and env_state (..., >= 3: block x, y, angle) -> (..., 6), the reader's outputs' units."""
    return torch.cat([(agent_px / 256.0 - 1.0).float(), pose_target(env_state)], -1)


def save_reader(reader: StateReader, path: str | Path, record: dict) -> None:
    from hclsm.training.checkpoint import save_fitted  # temp file, then rename

    save_fitted(reader, path, FORMAT, record)


def load_reader(path: str | Path | None = None, device: str | torch.device = "cpu") -> StateReader:
    """The reader a `fit_reader` file holds (default: the shipped checkpoints/state_reader.pt), in eval mode."""
    from hclsm.training.checkpoint import load_fitted

    return load_fitted(path or DEFAULT_READER, FORMAT, "state reader",
                       "train one with `python -m hclsm.training.fit_reader`",
                       lambda **cfg: StateReader(StateReaderConfig(**cfg)), device,
                       "; an HCLSM checkpoint goes to --checkpoint")
