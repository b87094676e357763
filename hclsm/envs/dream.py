"""`HCLSM-Dream-PushT`: the learned world model as a gymnasium environment (single and vectorised).

    import gymnasium as gym, hclsm
    env = gym.make("HCLSM-Dream-PushT")                            # shipped checkpoint, pixels_agent_pos
    env = gym.make("HCLSM-Dream-PushT", obs_type="latent")        # slots + alive probabilities
    venv = gym.make_vec("HCLSM-Dream-PushT", num_envs=256, vectorization_mode="vector_entry_point")

`reset` starts from real context frames: by default the first frame of `gym_pusht` reset with
the same seed (so it works out of the box), or a random frame of `dataset` (a PushTClips), or
`options={"frames": (T,96,96,3) uint8, "actions": (T-1,2) world units}`. `step` advances
`model.step`; the reward is the reward head's (coverage/0.95, clipped); `terminated` when the
predicted reward reaches `success_reward`; truncation at 300 steps (registration). Spaces are
gym_pusht's: actions are absolute targets in [0, 512]^2.

Pixels (`pixels_agent_pos` observations and `render`) come from `pixel_decoder`: "frame", the fast frame
decoder distilled from the model's own decoder (hclsm.world_model.frame_decoder; `frame_decoder` = its file,
default the shipped checkpoints/frame_decoder.pt, which belongs to the shipped model only), or "slots", the
model's broadcast decoder (`model.render`, several times slower on a CPU). "auto" (the default) takes the
shipped frame decoder when it was distilled from this model, else the broadcast decoder.

`compile=True` (or a torch.compile backend's name) compiles the step (dynamics + reward head) and the pixel
observation (decoder + agent head) once each, the state's history padded to the model's window so every step
has one shape. The first step then compiles (13-20 s on this project's 2-core CPU); later ones skip the Python
and per-op overhead of the eager step (1.5-2.1x the single env's pixel steps/s there in session 25, README).
`compile="aoti"` exports the same two functions with torch.export and builds each into an AOTInductor package
(weights frozen into the code, small matmuls as autotuned C++ micro-GEMMs: hclsm.aoti), which a step then calls
with no Dynamo guards and no Python wrapper around the kernels: the fastest env on a CPU (README). Its first step
builds for about 3 minutes on that CPU, so the packages are kept in `aoti_cache` (default $HCLSM_CACHE/aoti, else
~/.cache/hclsm/aoti), keyed by the exported graph, the weights, the build options and the torch version, and a later
env with the same ones loads them instead: its first step took 18 s on that CPU, 14 s of it torch's one-time set-up
for the first package a process loads. Off by default, so `gym.make` returns at once.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from torch import nn

from hclsm.aoti import aoti_package, default_aoti_cache
from hclsm.world_model.decoder import to_uint8
from hclsm.world_model.dynamics.hierarchy import DynState
from hclsm.world_model.model import LatentState

OBS_TYPES = ("pixels_agent_pos", "latent")
PIXEL_DECODERS = ("auto", "frame", "slots")


def pixel_renderer(model, pixel_decoder: str = "auto", frame_decoder=None, device="cpu"):
    """(state -> image (B, 3, 96, 96) float, name "frame" or "slots"): what the dream env draws its pixels with.

    pixel_decoder "frame" with a frame decoder distilled from another world model (its fit record's fingerprint of
    the weights that make and draw the slots, `slot_space_fingerprint`: a model whose dynamics or heads were refit
    keeps its frame decoder) is a ValueError naming the fix; "auto" falls back to the broadcast decoder instead, unless
    `frame_decoder` names a file, which is then used or refused as with "frame"."""
    if pixel_decoder not in PIXEL_DECODERS:
        raise ValueError(f"pixel_decoder must be one of {PIXEL_DECODERS}, got {pixel_decoder!r}")

    if pixel_decoder == "slots":
        return model.render, "slots"
    from hclsm.training.checkpoint import CheckpointError, slot_space_fingerprint
    from hclsm.world_model.frame_decoder import DEFAULT_FRAME_DECODER, load_frame_decoder

    lenient = pixel_decoder == "auto" and frame_decoder is None
    try:
        fd = load_frame_decoder(frame_decoder, device)
    except CheckpointError:
        if lenient:
            return model.render, "slots"
        raise
    theirs, ours = fd.fit_record.get("teacher_fingerprint"), slot_space_fingerprint(model)
    if theirs != ours:
        if lenient:
            return model.render, "slots"
        raise ValueError(f"frame decoder {frame_decoder or DEFAULT_FRAME_DECODER} was distilled from another world "
                         f"model (fingerprint {theirs}, this model's {ours}); fit one for this model with `python -m "
                         f"hclsm.training.fit_frame_decoder --checkpoint CKPT --data DIR --out FILE` and pass "
                         f"frame_decoder=FILE, or use pixel_decoder='slots'")

    return _FrameRenderer(fd), "frame"


def step_with_reward(model, state: LatentState, actions: torch.Tensor, check_finite: bool):
    """The dream env's step: (B, 2) normalised actions (checked by check_actions) -> the next state and its reward
    (B,) in [0, 1]."""
    nxt = model._step(state, actions, check_finite=check_finite)
    return nxt, model.reward(nxt).clamp(0, 1)


class _FrameRenderer(nn.Module):
    """state -> the frame decoder's image (B, 3, 96, 96): a module, so an exported pixel graph holds its weights."""

    def __init__(self, decoder):
        super().__init__()
        self.decoder = decoder

    def forward(self, state):
        return self.decoder(state.slots, state.alive)


class PixelObservation(nn.Module):
    """Slots (B, N, d) and alive (B, N) -> the pixel observation: (B, 96, 96, 3) uint8 and the agent head's (B, 2) in
    normalised units. Slots, not the state: pixels do not read the dynamics' history, whose length changes from reset
    to the first step, and a compiled function would compile again for it."""

    def __init__(self, model, render):
        super().__init__()
        self.model = model
        self.render = render  # the frame decoder (a module, exported with this one) or model.render

    def forward(self, slots: torch.Tensor, alive: torch.Tensor):
        state = LatentState(slots, alive, None)
        return to_uint8(self.render(state)).permute(0, 2, 3, 1), self.model.agent_position(state)


class FlatStep(nn.Module):
    """The env's step on flat tensors, for torch.export (which takes tensors, not a LatentState): slots (B, N, d),
    alive (B, N), the DynState's h_obj, h_glob, hist (B, L, d), hist_ev (B, L), hist_valid (B, L) bool, and normalised
    actions (B, 2) -> the next state's same eight tensors, then the reward (B,) in [0, 1]."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, slots, alive, h_obj, h_glob, hist, hist_ev, hist_valid, actions):
        state = LatentState(slots, alive, DynState(h_obj, h_glob, hist, hist_ev, hist_valid))
        nxt, reward = step_with_reward(self.model, state, actions, check_finite=False)
        return (*FlatStep.flat(nxt), reward)

    @staticmethod
    def flat(state: LatentState) -> tuple:
        d = state.dyn
        return state.slots, state.alive, d.h_obj, d.h_glob, d.hist, d.hist_ev, d.valid()

    @staticmethod
    def unflat(out: tuple) -> tuple[LatentState, torch.Tensor]:
        return LatentState(out[0], out[1], DynState(*out[2:7])), out[7]


def _spaces(model, obs_type: str):
    if obs_type not in OBS_TYPES:
        raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")
    if obs_type == "latent":
        n, d = model.cfg.n_slots, model.cfg.d_slot
        obs = spaces.Box(-np.inf, np.inf, (n * d + n,), np.float32)
    else:
        obs = spaces.Dict({"pixels": spaces.Box(0, 255, (96, 96, 3), np.uint8),
                           "agent_pos": spaces.Box(np.zeros(2), np.full(2, 512.0), dtype=np.float64)})
    return obs, spaces.Box(0.0, 512.0, (2,), np.float32)


class _DreamCore:
    """Batched dream dynamics shared by the single and the vector env."""

    def __init__(self, checkpoint=None, model=None, obs_type="pixels_agent_pos", device=None, dataset=None,
                 success_reward: float = 0.98, pixel_decoder: str = "auto", frame_decoder=None,
                 compile: bool | str = False, aoti_cache=None):
        from hclsm.training.checkpoint import load_model

        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.model = model.to(self.device).eval() if model is not None else load_model(checkpoint, self.device)
        self.obs_type, self.dataset, self.success_reward = obs_type, dataset, success_reward
        self.obs_space, self.act_space = _spaces(self.model, obs_type)
        self.render_pixels, self.pixel_decoder = pixel_renderer(self.model, pixel_decoder, frame_decoder, self.device)
        self._pixels = PixelObservation(self.model, self.render_pixels)
        self._sim = None
        self.state = None
        self._compiled = bool(compile)
        self._aoti_pending = compile == "aoti"  # built at the first step, which knows the state's shapes
        self.aoti_cache = Path(aoti_cache) if aoti_cache is not None else default_aoti_cache()
        self._next, self._draw = self._advance, self._pixels
        if compile and not self._aoti_pending:
            backend = "inductor" if compile is True else compile
            self._next = torch.compile(self._advance, backend=backend, dynamic=False)
            self._draw = torch.compile(self._pixels, backend=backend, dynamic=False)

    def context(self, rng: np.random.Generator, seed, options) -> tuple[np.ndarray, np.ndarray]:
        """One env's real context: frames (T,96,96,3) uint8, actions (T-1,2) world units."""
        options = options or {}
        if "frames" in options:
            frames = np.asarray(options["frames"])
            if frames.ndim == 3:
                frames = frames[None]
            if frames.ndim != 4 or frames.shape[1:] != (96, 96, 3) or frames.dtype != np.uint8:
                raise ValueError(f"options['frames'] must be (T, 96, 96, 3) uint8, got {frames.shape} {frames.dtype}")
            acts = np.asarray(options.get("actions", np.zeros((len(frames) - 1, 2))), dtype=np.float32)
            if acts.shape != (len(frames) - 1, 2):
                raise ValueError(f"options['actions'] must be ({len(frames) - 1}, 2), got {acts.shape}")
            return frames, acts
        if self.dataset is not None:
            e = int(rng.choice(self.dataset.episodes))
            ep = self.dataset.episode(e)
            t = int(rng.integers(0, len(ep["frames"])))
            return ep["frames"][t:t + 1], np.zeros((0, 2), np.float32)
        from hclsm.envs import pusht_sim

        if self._sim is None:
            self._sim = pusht_sim.make_env()
        obs, _ = self._sim.reset(seed=None if seed is None else int(seed))
        return obs["pixels"][None], np.zeros((0, 2), np.float32)

    @torch.no_grad()
    def observe(self, contexts) -> None:
        """Encode one context per env (equal lengths) into self.state."""
        T = len(contexts[0][0])
        if any(len(f) != T for f, _ in contexts):
            raise ValueError("all contexts of a vector reset must have the same number of frames")
        f = torch.from_numpy(np.stack([c[0] for c in contexts])).permute(0, 1, 4, 2, 3).to(self.device)
        a = torch.from_numpy(np.stack([c[1] for c in contexts])).to(self.device)
        a = self.model.normalizer.normalize(a.double()).float() if T > 1 else None
        return self.model.observe(f, a)

    def check_actions(self, actions: np.ndarray, n: int) -> np.ndarray:
        a = np.asarray(actions, dtype=np.float32).reshape(n, -1) if np.ndim(actions) else None
        if a is None or a.shape != (n, 2):
            raise ValueError(f"action must have shape {(2,) if n == 1 else (n, 2)}, got {np.shape(actions)}")
        if not np.isfinite(a).all():
            raise ValueError(f"action contains NaN or inf: {actions}")
        if (a < 0).any() or (a > 512).any():
            raise ValueError(f"action {actions} is outside the action space [0, 512]^2; wrap the env in "
                             "gymnasium.wrappers.ClipAction to clip instead")
        return a

    def _advance(self, state, actions: torch.Tensor):
        # the compiled step skips the NaN check, which waits on its value; the checked actions keep it finite
        return step_with_reward(self.model, state, actions, check_finite=not self._compiled)

    def _build_aoti(self, state: LatentState, actions: torch.Tensor) -> None:
        """Replace the step and the pixel observation by AOTInductor packages at these shapes (compile="aoti")."""
        step = aoti_package(FlatStep(self.model), (*FlatStep.flat(state), actions), self.aoti_cache, "step")
        self._next = lambda st, a: FlatStep.unflat(step(*FlatStep.flat(st), a))
        if self.obs_type != "latent":
            self._draw = aoti_package(self._pixels, (state.slots, state.alive), self.aoti_cache, "pixels")

    @torch.no_grad()
    def step(self, actions: np.ndarray):
        state = self.state.padded(self.model.cfg.history) if self._compiled else self.state
        a = self.model.normalizer.normalize(torch.from_numpy(actions).to(self.device).double()).float()
        if self._aoti_pending:
            self._build_aoti(state, a)
            self._aoti_pending = False
        self.state, reward = self._next(state, a)
        return reward.cpu().numpy().astype(np.float64)

    @torch.no_grad()
    def observations(self, state=None):
        st = state if state is not None else self.state
        if self.obs_type == "latent":
            return latent_observation(st).cpu().numpy()
        img, agent = self._draw(st.slots, st.alive)
        agent = self.model.normalizer.unnormalize(agent.double()).clamp(0, 512)
        return {"pixels": img.cpu().numpy(), "agent_pos": agent.cpu().numpy()}


def latent_observation(state) -> torch.Tensor:
    """A LatentState -> the `latent` observation (B, N * d + N): slots flattened, then alive probabilities."""
    return torch.cat([state.slots.flatten(1), state.alive], 1).float()


def _row(obs, i):
    return obs[i] if isinstance(obs, np.ndarray) else {k: v[i] for k, v in obs.items()}


class HCLSMDreamEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, checkpoint=None, model=None, obs_type: str = "pixels_agent_pos", device=None, dataset=None,
                 render_mode: str | None = "rgb_array", success_reward: float = 0.98, pixel_decoder: str = "auto",
                 frame_decoder=None, compile: bool | str = False, aoti_cache=None):
        super().__init__()
        self.core = _DreamCore(checkpoint, model, obs_type, device, dataset, success_reward, pixel_decoder,
                               frame_decoder, compile, aoti_cache)
        self.observation_space, self.action_space = self.core.obs_space, self.core.act_space
        self.render_mode = render_mode
        self._obs = None

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.core.state = self.core.observe([self.core.context(self.np_random, seed, options)])
        self._obs = self.core.observations()
        return _row(self._obs, 0), {}

    def step(self, action):
        if self.core.state is None:
            raise RuntimeError("call reset() before step()")
        r = self.core.step(self.core.check_actions(action, 1))
        self._obs = self.core.observations()
        terminated = bool(r[0] >= self.core.success_reward)
        return _row(self._obs, 0), float(r[0]), terminated, False, {"is_success": terminated}

    def render(self):
        if self.core.state is None:
            return None
        if self.core.obs_type == "latent":
            with torch.no_grad():
                return to_uint8(self.core.render_pixels(self.core.state)[0]).permute(1, 2, 0).cpu().numpy()
        return self._obs["pixels"][0]


class HCLSMDreamVectorEnv(VectorEnv):
    """A batch of dream envs stepped together on the model's device (same-step autoreset)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 8, checkpoint=None, model=None, obs_type: str = "pixels_agent_pos",
                 device=None, dataset=None, max_episode_steps: int = 300, success_reward: float = 0.98,
                 pixel_decoder: str = "auto", frame_decoder=None, compile: bool | str = False, aoti_cache=None,
                 **_):
        self.core = _DreamCore(checkpoint, model, obs_type, device, dataset, success_reward, pixel_decoder,
                               frame_decoder, compile, aoti_cache)
        self.num_envs, self.max_episode_steps = num_envs, max_episode_steps
        self.single_observation_space, self.single_action_space = self.core.obs_space, self.core.act_space
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self.t = np.zeros(num_envs, dtype=np.int64)
        self._rngs = [np.random.default_rng(i) for i in range(num_envs)]
        self._seeds: list = [None] * num_envs

    def reset(self, *, seed=None, options=None):
        seeds = list(range(seed, seed + self.num_envs)) if isinstance(seed, int) else (seed or [None] * self.num_envs)
        self._rngs = [np.random.default_rng(s) for s in seeds]
        self._seeds = seeds
        self.core.state = self.core.observe([self.core.context(self._rngs[i], seeds[i], options)
                                             for i in range(self.num_envs)])
        self.t[:] = 0
        return self.core.observations(), {}

    def step(self, actions):
        r = self.core.step(self.core.check_actions(actions, self.num_envs))
        self.t += 1
        obs = self.core.observations()
        term = r >= self.core.success_reward
        trunc = (self.t >= self.max_episode_steps) & ~term
        infos: dict = {"is_success": term.copy()}
        done = term | trunc
        if done.any():
            idx = np.nonzero(done)[0]
            infos["final_obs"] = obs
            fresh = self.core.observe([self.core.context(self._rngs[i], None, None) for i in idx])
            sel = torch.as_tensor(idx, device=self.core.device)
            st = self.core.state
            N = st.slots.shape[1]
            st.slots[sel], st.alive[sel] = fresh.slots, fresh.alive
            h = st.dyn.h_obj.view(-1, N, *st.dyn.h_obj.shape[1:])
            h[sel] = fresh.dyn.h_obj.view(-1, N, *fresh.dyn.h_obj.shape[1:])
            st.dyn.h_glob[sel] = fresh.dyn.h_glob
            st.dyn = _with_fresh_history(st.dyn, sel, fresh.dyn)
            self.t[idx] = 0
            obs = self.core.observations()
        return obs, r, term, trunc, infos


def _with_fresh_history(dyn, rows: torch.Tensor, fresh):
    """The batch's L1/L2 history with `rows` replaced by `fresh`'s (one row each), right-aligned.

    Rows share one (B, L, d) history; a reset row's shorter history is left-padded and the padding
    marked invalid (`DynState.hist_valid`), so that env continues exactly as a fresh single env would."""
    from hclsm.world_model.dynamics.hierarchy import DynState

    dyn = dyn.padded(fresh.hist.shape[1])  # a fresh context longer than the shared window: left-pad every row
    valid, fvalid = dyn.valid(), fresh.valid()
    L, Lf = dyn.hist.shape[1], fresh.hist.shape[1]
    hist, hist_ev, valid = dyn.hist.clone(), dyn.hist_ev.clone(), valid.clone()
    hist[rows], hist_ev[rows], valid[rows] = 0.0, 0.0, False
    if Lf:
        hist[rows, L - Lf:], hist_ev[rows, L - Lf:], valid[rows, L - Lf:] = fresh.hist, fresh.hist_ev, fvalid
    return DynState(dyn.h_obj, dyn.h_glob, hist, hist_ev, valid)
