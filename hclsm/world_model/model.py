"""HCLSM: wires perception, slots, decoder, dynamics hierarchy, causal graph and heads together.

The interface planners and envs may call (DESIGN.md):

    state  = model.observe(frames, actions)   # (B,T,3,96,96) uint8/float, (B,T-1 or T,2) -> LatentState at T-1
    states = model.imagine(state, actions)    # (B,H,2) -> LatentState with a time axis (B,H,...)
    state  = model.step(state, action)        # (B,2) -> LatentState one step later
    r      = model.reward(state)              # (B,) predicted next.reward (coverage / 0.95, clipped)
    img    = model.render(state)              # (B,3,96,96) float in [0,1]

Actions are normalised to [-1, 1] (`model.normalizer` maps them to and from gym_pusht's [0,512]^2).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from hclsm.config import HCLSMConfig
from hclsm.data.normalize import ActionNormalizer
from hclsm.world_model.decoder import BroadcastDecoder
from hclsm.world_model.dynamics.hierarchy import Dynamics, DynState, pool
from hclsm.world_model.memory import HopfieldMemory
from hclsm.world_model.perception import Perception
from hclsm.world_model.slots import SlotAttention


@dataclass
class LatentState:
    slots: torch.Tensor  # (B, N, d)
    alive: torch.Tensor  # (B, N) existence probabilities
    dyn: DynState  # SSM states + L1/L2 history

    def padded(self, length: int) -> LatentState:
        """This state with its L1/L2 history left-padded to `length` (DynState.padded)."""
        return LatentState(self.slots, self.alive, self.dyn.padded(length))

    def index(self, idx) -> LatentState:
        """Select / repeat batch rows (e.g. one state -> K candidates with idx = zeros(K))."""
        d = self.dyn
        N = self.slots.shape[1]
        obj = d.h_obj.reshape(-1, N, *d.h_obj.shape[1:])[idx].reshape(-1, *d.h_obj.shape[1:])
        valid = d.hist_valid[idx] if d.hist_valid is not None else None
        return LatentState(self.slots[idx], self.alive[idx],
                           DynState(obj, d.h_glob[idx], d.hist[idx], d.hist_ev[idx], valid))


@dataclass
class Trajectory:
    """Imagined states along a horizon: slots (B,H,N,d), alive (B,H,N); `last` is the final LatentState;
    actions (B,H,2): the normalised actions imagined (costs that model the agent themselves read them)."""

    slots: torch.Tensor
    alive: torch.Tensor
    last: LatentState
    actions: torch.Tensor | None = None


class HCLSM(nn.Module):
    def __init__(self, cfg: HCLSMConfig | None = None, normalizer: ActionNormalizer | None = None):
        super().__init__()
        self.cfg = cfg = cfg or HCLSMConfig.preset("small")
        self.normalizer = normalizer or ActionNormalizer.world()
        d = cfg.d_slot
        self.perception = Perception(cfg)
        self.slot_attention = SlotAttention(cfg)
        self.decoder = BroadcastDecoder(cfg)
        self.dynamics = Dynamics(cfg)
        self.reward_head = nn.Sequential(nn.Linear(2 * d, d), nn.GELU(), nn.Linear(d, 1))
        self.agent_head = nn.Sequential(nn.Linear(2 * d, d), nn.GELU(), nn.Linear(d, 2))
        self.pose_head = nn.Sequential(nn.Linear(2 * d, d), nn.GELU(), nn.Linear(d, 4))  # block x, y, cos, sin
        self.memory = HopfieldMemory(d) if cfg.use_memory else None

    # ---------------------------------------------------------------- input checks
    def _frames(self, frames: torch.Tensor) -> torch.Tensor:
        s = self.cfg.image_size
        if frames.dim() != 5 or tuple(frames.shape[2:]) != (3, s, s):
            hint = " (channels last? use frames.permute(0, 1, 4, 2, 3))" if frames.dim() == 5 and frames.shape[-1] == 3 else ""
            raise ValueError(f"frames must be (B, T, 3, {s}, {s}); got {tuple(frames.shape)}{hint}")
        if frames.dtype == torch.uint8:
            return frames.float() / 255.0
        if not torch.isfinite(frames).all():
            raise ValueError("frames contain NaN or inf")
        return frames.float()

    @staticmethod
    def _actions(actions: torch.Tensor, B: int) -> torch.Tensor:
        if actions.dim() < 2 or actions.shape[0] != B or actions.shape[-1] != 2:
            raise ValueError(f"actions must be (B={B}, ..., 2) normalised to [-1, 1]; got {tuple(actions.shape)}")
        if not torch.isfinite(actions).all():
            raise ValueError("actions contain NaN or inf; actions are normalised targets in [-1, 1]")
        return actions.float()

    # ---------------------------------------------------------------- heads
    def _features(self, slots, alive):
        w = alive[..., None].to(slots.dtype)
        return torch.cat([pool(slots, alive), (slots * w).amax(-2)], -1)

    def reward(self, state: LatentState | Trajectory) -> torch.Tensor:
        """Predicted PushT reward (coverage/0.95 clipped) of a state: (B,) or (B, H) for a trajectory."""
        return torch.sigmoid(self.reward_head(self._features(state.slots, state.alive)).squeeze(-1).float())

    def agent_position(self, state: LatentState | Trajectory) -> torch.Tensor:
        """Agent xy in normalised action units: (B, 2) or (B, H, 2)."""
        return self.agent_head(self._features(state.slots, state.alive)).float()

    def block_pose(self, state: LatentState | Trajectory) -> torch.Tensor:
        """Block (x, y, cos, sin) with x, y in normalised world units (px / 256 - 1): (B, 4) or (B, H, 4)."""
        return self.pose_head(self._features(state.slots, state.alive)).float()

    def render(self, state: LatentState) -> torch.Tensor:
        """Decode a state to (B, 3, 96, 96) float in [0, 1]."""
        return self.decoder(state.slots, state.alive)[0]

    def alive_probs(self, slots: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.slot_attention.alive_logits(slots).float())

    # ---------------------------------------------------------------- perception + tracking
    def encode_sequence(self, frames: torch.Tensor, actions: torch.Tensor | None, need_state: bool = True):
        """Slot posteriors along a clip, each frame's slot attention started from the dynamics' prediction
        or the previous frame's slots (`cfg.track_init`).

        frames (B,T,3,96,96) float, actions (B,T-1|T,2) -> dict(slots (B,T,N,d), alive_logits (B,T,N),
        attn (B,T,N,M), tokens (B,T,M,d), dyn: DynState after the T-1 actions). need_state=False (the
        training losses, which run the dynamics on the whole clip themselves): with track_init="previous"
        the per-frame dynamics steps are skipped and dyn is None.
        """
        cfg = self.cfg
        track = cfg.track_init == "prediction"
        run_dynamics = track or need_state
        B, T = frames.shape[:2]
        tokens = self.perception(frames.reshape(B * T, *frames.shape[2:])).reshape(B, T, cfg.n_tokens, -1)
        init = self.slot_attention.initial(B)
        dyn = self.dynamics.initial_state(B, frames.device)
        slots, logits, attns = [], [], []
        for t in range(T):
            s, attn = self.slot_attention(tokens[:, t], init, cfg.slot_iters if t == 0 else cfg.slot_iters_tracking)
            lg = self.slot_attention.alive_logits(s)
            slots.append(s)
            logits.append(lg)
            attns.append(attn)
            if t < T - 1:
                # The init for t+1 is the dynamics' prediction (or frame t's slots); no gradient flows
                # through it (the prediction loss trains the dynamics on the parallel pass).
                with torch.no_grad():
                    alive = torch.sigmoid(lg.float())
                    if run_dynamics:
                        # the expected graph (no Gumbel noise): tracking is deterministic given the data
                        pred, dyn, _, _ = self.dynamics.step(s.detach(), alive, actions[:, t], dyn, sample=False)
                    start = pred if track else s.detach()
                    init, _ = self.slot_attention.births(tokens[:, t], start, attn, alive)
        slots_t, logits_t = torch.stack(slots, 1), torch.stack(logits, 1)
        return {"slots": slots_t, "alive_logits": logits_t, "attn": torch.stack(attns, 1), "tokens": tokens,
                "dyn": dyn if run_dynamics else None}

    # ---------------------------------------------------------------- public interface
    def observe(self, frames: torch.Tensor, actions: torch.Tensor | None = None) -> LatentState:
        """History frames (B,T,3,96,96) + actions (B,T-1,2) (a (B,T,2) array's last action is ignored: it
        is the one about to be taken) -> LatentState at the last frame."""
        frames = self._frames(frames)
        B, T = frames.shape[:2]
        if T > 1:
            if actions is None:
                raise ValueError(f"observe needs the {T - 1} actions between the {T} frames")
            actions = self._actions(actions, B)
            if actions.shape[1] not in (T - 1, T):
                raise ValueError(f"got {actions.shape[1]} actions for {T} frames; expected {T - 1} (or {T})")
            actions = actions[:, : T - 1]
        return self.last_state(self.encode_sequence(frames, actions))

    @staticmethod
    def last_state(enc: dict) -> LatentState:
        """An `encode_sequence` result (with need_state) -> the LatentState at its last frame, as `observe` gives."""
        return LatentState(enc["slots"][:, -1], torch.sigmoid(enc["alive_logits"][:, -1].float()), enc["dyn"])

    def step(self, state: LatentState, action: torch.Tensor) -> LatentState:
        """One imagined step: action (B, 2) in [-1, 1] -> next LatentState."""
        return self._step(state, self._actions(action, state.slots.shape[0]), check_finite=True)

    def _step(self, state: LatentState, action: torch.Tensor, check_finite: bool) -> LatentState:
        z, dyn, _, _ = self.dynamics.step(state.slots, state.alive, action, state.dyn, check_finite=check_finite)
        return LatentState(z, self.alive_probs(z), dyn)

    def imagine(self, state: LatentState, actions: torch.Tensor) -> Trajectory:
        """Roll (B, H, 2) actions from `state` without pixels -> Trajectory of H next states.

        The actions are checked once here, not per step: a NaN check waits for the GPU, and a
        horizon of such waits kept a GPU replan launch-bound."""
        return self.rollout(state, self._actions(actions, state.slots.shape[0]))

    def rollout(self, state: LatentState, actions: torch.Tensor, step: Callable | None = None) -> Trajectory:
        """`imagine` without the input checks, for callers that validated their actions (a planner's
        samples are clamped to [-1, 1]) or must not wait for the GPU (a CUDA-graph capture).
        step: `(state, action) -> state` in place of the unchecked `_step` (a compiled one, `compiled_step`)."""
        slots, alive = [], []
        for h in range(actions.shape[1]):
            state = step(state, actions[:, h]) if step is not None else self._step(state, actions[:, h], False)
            slots.append(state.slots)
            alive.append(state.alive)
        return Trajectory(torch.stack(slots, 1), torch.stack(alive, 1), state, actions)

    def compiled_step(self, backend: str = "inductor") -> Callable:
        """`torch.compile` of the unchecked step for fixed shapes: planners call it 25 x 30 times per
        replan with the same shapes once the state's history is padded (`LatentState.padded`)."""
        return torch.compile(functools.partial(self._step, check_finite=False), dynamic=False, backend=backend)

    def compile_pixels(self, backend: str = "inductor") -> HCLSM:
        """`torch.compile` the pixel layers in place: perception, slot attention and decoder, which run on every
        frame of a clip (B x T images). The dynamics stay eager (their Triton scan
        is a custom autograd function), and so do births (a data-dependent number of slots). In place
        (`nn.Module.compile`), so state_dict keys, checkpoints and the EMA target's pairing are unchanged."""
        for m in (self.perception, self.slot_attention, self.decoder):
            m.compile(backend=backend)
        return self

    def forward(self, batch: dict, target: HCLSM, stage: int) -> dict:
        """The training losses (hclsm.world_model.losses); DDP/FSDP call this."""
        from hclsm.world_model.losses import compute_losses

        return compute_losses(self, target, batch, stage)

    def extra_repr(self) -> str:
        n = sum(p.numel() for p in self.parameters())
        return f"preset={self.cfg.preset_name}, params={n / 1e6:.2f}M"

