"""HCLSM configuration: one dataclass, three presets (tiny: CPU tests; small: shipped default; base)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field


@dataclass
class HCLSMConfig:
    preset_name: str = "small"
    # perception (ViT over 96x96, patch 8 -> 144 tokens)
    image_size: int = 96
    patch: int = 8
    d_model: int = 192
    vit_depth: int = 4
    n_heads: int = 4
    # slots
    n_slots: int = 6
    d_slot: int = 128
    slot_iters: int = 3  # first frame; later frames start from track_init's slots
    slot_iters_tracking: int = 1
    # where frame t+1's slot attention starts: "prediction" = the dynamics' prediction (SAVi); "previous" =
    # frame t's slots. A dynamics that maps distinct slots onto one vector makes tracked slots copies of
    # each other within a clip (slot similarity 0.43 at frame 0 -> 0.99 at frame 1 in the 2026-12-14 model).
    # "previous" + dyn_grad_to_slots=False are the defaults since 2026-12-14: tiny preset, 1,500 steps on
    # the CPU, FG-ARI 0.736 vs 0.222 in one run, but 0.257 when the same settings were trained again
    # (2026-12-15: a different random stream), so seeds decide more than these settings there
    # (checkpoints/MODEL_CARD.md). On the small preset (H100, 2026-12-15, 1,952 steps, the shipped model)
    # FG-ARI 0.826 vs 0.230 for the 2026-12-14 model trained without them
    track_init: str = "previous"
    slot_init_noise: float = 0.0  # std of Gaussian noise on the learned slot starts while training (symmetry breaking)
    birth_threshold: float = 0.5  # residual attention a token must exceed for a dead slot to be born there
    alive_threshold: float = 0.5
    min_owned_pixels: int = 8  # a slot owning fewer argmax pixels is taught to die (agent: ~28 px)
    existence_from_stage: int = 1  # 2: no existence loss (every slot alive) until slots have specialised
    # what "owning a pixel" means for the existence target: "masks" = the argmax of the rendered alpha masks,
    # which carry log p_alive, so a slot that starts to die loses pixels and is taught to die faster;
    # "unbiased" = the argmax of the decoder's own alpha logits, as if every slot were alive, which breaks
    # that loop. The default since 2026-12-14: on the small preset (H100, same data) "masks" ended with one
    # slot alive and FG-ARI 0.000, "unbiased" kept 6 of 6 alive in 4 of 4 seeds, FG-ARI 0.18-0.26; on the
    # tiny preset, where no slot dies either way, 0.278 vs 0.263 (checkpoints/MODEL_CARD.md)
    # "needed" (losses.slots_needed): a slot is used when a smallest set of slots that paints the frame as all of
    # them do needs it, so of two slots painting the same table one is taught to die. Fine-tuning the shipped model
    # 973 steps with it (H200, session 47): 3.98 slots alive against 5.95 with "unbiased", FG-ARI 0.720 against 0.699
    # (the shipped model: 0.826, 5.06 alive); the shipped model's existence head alone is refit to it instead
    # (hclsm.training.fit_existence)
    existence_target: str = "unbiased"
    # "needed": a pixel counts as repainted when a colour channel moves by more than this (as foreground_weights)
    needed_change: float = 0.15
    # decoder (spatial broadcast at dec_grid x dec_grid, upsampled by transposed convs to 96x96)
    dec_channels: int = 48
    dec_grid: int = 12
    dec_rgb: str = "linear"  # "sigmoid" only for checkpoints trained before 2026-12-13 (it saturates on white)
    dec_pos_map: bool = True  # learned (dec_channels, dec_grid, dec_grid) map added to the broadcast
    dec_norm: bool = True  # GroupNorm in the decoder's upsampling stack
    # each slot also emits a frame (position, heading) and every pixel's coordinates in it enter each decoder stage,
    # so that a shape drawn in the frame turns with it (hclsm.world_model.decoder); pretraining has it off, the
    # shipped model's decoder was refit with it and dec_frame_mlp (session 49)
    dec_slot_frames: bool = False
    # with dec_slot_frames: hidden width of a per-pixel MLP on each 96 x 96 pixel's coordinates in its slot's frame
    # (conditioned on the slot's code) whose output adds to the decoder's (0: off). The frames' 1x1 convolutions are
    # linear in the frame's Fourier features, too smooth for the T's 5.6 px arms: fit to the block's mask from its
    # true pose they reach an IoU of 0.100, the MLP 0.898 (benchmarks/frame_shape_fit.py, session 49)
    dec_frame_mlp: int = 0
    # dynamics
    d_action: int = 2
    ssm_state: int = 16
    ssm_expand: int = 2
    event_layers: int = 1
    goal_queries: int = 2
    goal_layers: int = 1
    history: int = 32  # steps of L1/L2 context kept in imagination
    use_reference_ssm: bool = False  # plain PyTorch loop instead of hclsm.kernels fast paths (debugging)
    use_memory: bool = False  # Hopfield memory hook (hclsm.world_model.memory)
    gnn_chunk: int = 32  # all-pairs edges computed in chunks of source nodes above this many slots
    # loss weights
    w_recon_stage1: float = 5.0
    w_foreground: float = 10.0  # extra weight of pixels that differ from the batch's median frame
    w_diversity: float = 0.1
    w_existence: float = 0.1
    w_jepa: float = 1.0
    # how predicted slots are compared with their targets: "layer_norm" (each vector layer-normed first:
    # blind to scale, so imagined slots may drift in norm; the 2026-12-14 model's grew to 2.0x the posteriors'
    # over 25 steps, `hclsm.eval.prediction`'s latent_norm_ratio) or "raw" (squared error over the target's
    # mean square: scale counts too; safe from collapse only when the slots get no gradient from it,
    # dyn_grad_to_slots=False). "raw" with w_rollout_jepa=1 (the defaults since 2026-12-15) on the tiny preset,
    # 1,500 CPU steps, one seed: 5-step latent error 0.107 vs 0.521 with the former defaults (copy-last 0.426),
    # 25-step 0.75 vs 1.49 (copy 0.83-0.89), norm ratio at 25 steps 1.10 vs 1.74 (checkpoints/MODEL_CARD.md)
    jepa_space: str = "raw"
    # what predicted slots are compared with: "ema" (the EMA target encoder's slots of the next frame,
    # one slot-attention iteration from the online posterior: the guard against collapse when the
    # prediction terms train the slots) or "posterior" (the online posterior slots themselves, detached:
    # what observe gives and the decoder and heads read; safe only with dyn_grad_to_slots=False). Tiny preset,
    # 1,500 CPU steps, one seed, with raw + rollout: 1-step latent error 0.027 vs 0.094 with "ema" (copy-last
    # 0.135), 5- to 25-step errors alike (0.109 / 0.272 / 0.775 vs 0.107 / 0.240 / 0.752); no EMA forward
    jepa_target: str = "posterior"
    # False: the stage-2 terms (prediction, reward) train the dynamics, decoder and heads but not the
    # slots; perception then learns from stage 1's terms only (reconstruction, diversity, existence, heads)
    dyn_grad_to_slots: bool = False
    w_pred_recon: float = 1.0
    w_reward: float = 1.0
    w_agent: float = 1.0
    w_pose: float = 1.0
    # with dec_slot_frames and a dataset with observation.environment_state: every slot's frame is pulled towards
    # the block's recorded pose (hclsm.world_model.losses.frame_pose_loss), from stage 1 on. A heading learnt from
    # pixels alone gets no gradient while the block is drawn as a round blob (session 48); fit_decoder's
    # --frame-pose-weight is the same term on frozen slots (sessions 48-50). 0: off (lerobot/pusht has no such column)
    w_frame_pose: float = 0.0
    w_event: float = 0.1
    # stage 2: the agent / block-pose heads also read predicted and open-loop imagined slots. Off by default:
    # measured only as a 700-step CPU fine-tune of checkpoints/hclsm_tiny_cpu.pt together with
    # w_rollout_jepa=1 (2026-12-14, 30 val20 starts), where the 25-step block error fell from 293 to 242 px
    # (ridge probe) and 127 to 92 px (pose head), copy-last 57 px; from scratch (372 CPU steps, the settings
    # of that day) it ended with one slot alive
    w_imagined_heads: float = 0.0
    w_rollout_jepa: float = 1.0  # the open-loop imagined slots vs their targets (see jepa_space)
    w_causal_l1: float = 1e-3
    gumbel_tau: float = 0.5
    # training
    lr: float = 4e-4
    weight_decay: float = 0.05
    warmup: int = 200
    batch_size: int = 32
    clip_len: int = 8
    stage1_fraction: float = 0.3
    ema: float = 0.995
    grad_clip: float = 1.0
    rollout_steps: int = 3  # open-loop imagination steps trained in stage 2
    # comma-separated top-level modules that train (e.g. "decoder" to fine-tune the decoder alone on frozen slots);
    # "" = all of them
    train_modules: str = ""
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        # the string-valued choices, checked once here for presets, --set, replace() and loaded checkpoints
        for name, allowed in _CHOICES.items():
            value = getattr(self, name)
            if value not in allowed:
                raise ValueError(f"{name} must be {' or '.join(map(repr, allowed))}, got {value!r}")
        if self.jepa_target == "posterior" and self.dyn_grad_to_slots:
            raise ValueError("jepa_target='posterior' with dyn_grad_to_slots=True would let the prediction loss move "
                             "its own target (the slots); set dyn_grad_to_slots=False or jepa_target='ema'")
        if self.dec_frame_mlp < 0 or (self.dec_frame_mlp and not self.dec_slot_frames):
            raise ValueError(f"dec_frame_mlp={self.dec_frame_mlp}: must be >= 0, and > 0 only with "
                             f"dec_slot_frames=True (its inputs are the slots' frames)")
        if self.w_frame_pose < 0 or (self.w_frame_pose and not self.dec_slot_frames):
            raise ValueError(f"w_frame_pose={self.w_frame_pose}: must be >= 0, and > 0 only with dec_slot_frames=True "
                             f"(it teaches the slots' frames)")

    @property
    def n_tokens(self) -> int:
        return (self.image_size // self.patch) ** 2

    @classmethod
    def preset_names(cls) -> tuple[str, ...]:
        return tuple(_PRESETS)

    @classmethod
    def preset(cls, name: str, **overrides) -> HCLSMConfig:
        if name not in _PRESETS:
            raise ValueError(f"unknown preset {name!r}; choose from {tuple(_PRESETS)}")
        cfg = cls(preset_name=name, **_PRESETS[name])
        return cfg.replace(**overrides) if overrides else cfg

    def replace(self, **kw) -> HCLSMConfig:
        bad = set(kw) - {f.name for f in dataclasses.fields(self)}
        if bad:
            raise ValueError(f"unknown config fields {sorted(bad)}")
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> HCLSMConfig:
        d = dict(d)
        if "preset" in d:  # checkpoints written before the field was renamed
            d["preset_name"] = d.pop("preset")
        # checkpoints written before the decoder fix: sigmoid colours, no position map
        d.setdefault("dec_rgb", "sigmoid")
        d.setdefault("dec_pos_map", False)
        d.setdefault("dec_norm", False)
        d.setdefault("existence_target", "masks")  # checkpoints written before 2026-12-14 trained with it
        d.setdefault("track_init", "prediction")  # and tracked from the prediction,
        d.setdefault("dyn_grad_to_slots", True)  # with every loss training the slots
        d.setdefault("jepa_space", "layer_norm")  # and before 2026-12-15, predictions compared layer-normed
        d.setdefault("jepa_target", "ema")  # with the EMA encoder's slots
        return cls(**d)


_CHOICES: dict[str, tuple[str, ...]] = {
    "dec_rgb": ("linear", "sigmoid"),
    "existence_target": ("masks", "unbiased", "needed"),
    "track_init": ("prediction", "previous"),
    "jepa_space": ("layer_norm", "raw"),
    "jepa_target": ("ema", "posterior"),
}

_PRESETS: dict[str, dict] = {
    "tiny": dict(d_model=48, vit_depth=1, n_heads=2, n_slots=4, d_slot=32, slot_iters=2, dec_channels=16,
                 ssm_state=8, ssm_expand=1, history=12, batch_size=8, clip_len=6, warmup=20, lr=1e-3),
    "small": dict(),
    "base": dict(d_model=384, vit_depth=8, n_heads=6, n_slots=8, d_slot=256, dec_channels=64, ssm_state=32,
                 event_layers=2, goal_layers=2, batch_size=32, clip_len=16),
}
