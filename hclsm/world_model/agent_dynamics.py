"""The agent's own motion from its observed positions and the action targets (proprioceptive dynamics).

gym_pusht moves the agent, a kinematic body, toward each action target under a PD controller, so
per axis its position obeys a second-order linear recurrence,
    p[t+1] = c0 p[t] + c1 p[t-1] + c2 a[t] + c3 a[t-1] + c4,
whose five coefficients are fitted by least squares to a dataset's `observation.state` and `action`.
Fitted on data/sim_cpu it predicts val20's next agent position to 8e-6 px RMS (copy-last: 10 px;
`python -m hclsm.training.fit_agent_dynamics`, 2026-12-15). The world model's slots predict the
agent far worse (53 px off after 25 imagined steps under 20 px moves, benchmarks/results/planner_actions.md),
so planners cost the agent with this and the block with the world model.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

FORMAT = "hclsm-agent-dynamics-v1"
DEFAULT_AGENT_DYNAMICS = Path(__file__).resolve().parents[2] / "checkpoints" / "agent_dynamics.json"


@dataclass
class AgentDynamics:
    coef: tuple[float, float, float, float, float]  # c0..c4 above (px units; c4 in px)
    record: dict = field(default_factory=dict)  # what it was fitted on and how well

    def rollout(self, p_now: torch.Tensor, p_prev: torch.Tensor, a_prev: torch.Tensor,
                actions: torch.Tensor) -> torch.Tensor:
        """Positions after each action: p_now, p_prev, a_prev (2,) px; actions (K, H, 2) px -> (K, H, 2) px."""
        c0, c1, c2, c3, c4 = self.coef
        p, q = p_now.expand(actions.shape[0], 2), p_prev.expand(actions.shape[0], 2)
        a_last, out = a_prev.expand(actions.shape[0], 2), []
        for h in range(actions.shape[1]):  # H is a few tens of steps
            a = actions[:, h]
            p, q = c0 * p + c1 * q + c2 * a + c3 * a_last + c4, p
            a_last = a
            out.append(p)
        return torch.stack(out, 1)

    @classmethod
    def fit(cls, episodes: list[tuple[np.ndarray, np.ndarray]], record: dict | None = None) -> AgentDynamics:
        """episodes: (positions (T, 2), actions (T, 2)) px, action t taken at position t -> least-squares fit."""
        X, Y = design(episodes)
        if len(Y) < 5:
            raise ValueError(f"{len(Y) // 2} transitions are too few to fit 5 coefficients; episodes need >= 3 steps")
        coef, *_ = np.linalg.lstsq(X, Y, rcond=None)
        return cls(tuple(float(c) for c in coef), dict(record or {}))

    def rms_error(self, episodes: list[tuple[np.ndarray, np.ndarray]]) -> float:
        """RMS one-step error (px, per axis) over episodes."""
        X, Y = design(episodes)
        return float(np.sqrt(((X @ np.asarray(self.coef) - Y) ** 2).mean()))

    def save(self, path: str | Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps({"format": FORMAT, "coef": list(self.coef), "record": self.record}, indent=1))
        tmp.replace(path)  # a failed write never replaces a good file

    @classmethod
    def load(cls, path: str | Path | None = None) -> AgentDynamics:
        path = Path(path) if path is not None else DEFAULT_AGENT_DYNAMICS
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise ValueError(f"agent dynamics {path} does not exist; fit one with "
                             f"`python -m hclsm.training.fit_agent_dynamics`") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"agent dynamics {path} is not JSON ({e}); refit it") from None
        if not isinstance(d, dict) or d.get("format") != FORMAT or len(d.get("coef", ())) != 5:
            raise ValueError(f"{path} is not an agent-dynamics file (format {FORMAT!r} with 5 coefficients)")
        return cls(tuple(float(c) for c in d["coef"]), d.get("record", {}))


@dataclass
class AgentPath:
    """What the costs take as `agent_path`: (K, H, 2) normalised actions -> (K, H, 2) normalised agent positions,
    rolled from one present (p_now, p_prev, a_prev: (2,) px). A dataclass of tensors, not a closure, so that a
    CUDA graph recorded with one replan's cost reads the next replan's present (hclsm.planners.cuda_graph
    copies every tensor of a dataclass cost into its buffers before each replay)."""

    dynamics: AgentDynamics
    normalizer: object  # hclsm.data.normalize.ActionNormalizer of the model
    p_now: torch.Tensor
    p_prev: torch.Tensor
    a_prev: torch.Tensor

    def __call__(self, actions: torch.Tensor) -> torch.Tensor:
        n = self.normalizer
        return n.normalize(self.dynamics.rollout(self.p_now, self.p_prev, self.a_prev, n.unnormalize(actions)))


def design(episodes: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Rows [p_t, p_t-1, a_t, a_t-1, 1] -> p_t+1 for both axes of every step t with a predecessor and a successor."""
    X, Y = [], []
    for pos, act in episodes:
        p, a = np.asarray(pos, np.float64), np.asarray(act, np.float64)
        for ax in range(2):
            X.append(np.stack([p[1:-1, ax], p[:-2, ax], a[1:-1, ax], a[:-2, ax], np.ones(max(len(p) - 2, 0))], 1))
            Y.append(p[2:, ax])
    return np.concatenate(X) if X else np.zeros((0, 5)), np.concatenate(Y) if Y else np.zeros(0)
