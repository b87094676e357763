"""Two-stage offline pretraining: EMA target, AdamW + cosine warmup, bf16 autocast on GPU, clipping,
periodic validation, CSV log + PNG curves + slot-mask figure, atomic checkpoints, exact resume."""

from __future__ import annotations

import copy
import csv
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from hclsm.config import HCLSMConfig
from hclsm.data.clips import PushTClips
from hclsm.training.checkpoint import FORMAT, load_weights, read, save_atomic
from hclsm.world_model.losses import compute_losses
from hclsm.world_model.model import HCLSM

LOG_KEYS = ("total", "recon", "pred_recon", "rollout_recon", "jepa", "rollout_jepa", "imagined_heads", "reward",
            "agent", "pose", "frame_pose", "existence", "diversity", "event", "causal", "notears", "alive_slots")


@dataclass
class TrainResult:
    run_dir: Path
    step: int
    train_log: list[dict]
    val_log: list[dict]
    nonfinite_steps: int
    wall_s: float


def lr_at(step: int, total: int, cfg: HCLSMConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    p = (step - cfg.warmup) / max(1, total - cfg.warmup)
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


def stage_at(step: int, total: int, cfg: HCLSMConfig) -> int:
    return 1 if step < int(cfg.stage1_fraction * total) else 2


@torch.no_grad()
def ema_update(target: torch.nn.Module, model: torch.nn.Module, ema: float) -> None:
    """target <- ema * target + (1 - ema) * model, parameter by parameter; buffers copied."""
    # one fused launch per dtype/device group, not one per parameter (190 on the small preset)
    torch._foreach_lerp_(list(target.parameters()), list(model.parameters()), 1.0 - ema)
    for bt, bo in zip(target.buffers(), model.buffers(), strict=True):
        bt.copy_(bo)


def to_device(batch: dict, device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


class Trainer:
    def __init__(self, cfg: HCLSMConfig, train: PushTClips, val: PushTClips, run_dir: str | Path, steps: int,
                 device: str = "cpu", seed: int = 0, val_every: int = 200, ckpt_every: int = 500,
                 val_batches: int = 4, progress: bool = True, bf16: bool | None = None,
                 time_budget_s: float | None = None, shard: str = "episodes", fsdp: bool = False,
                 compile: str | None = None, channels_last: bool | None = None):
        """Under torchrun (torch.distributed initialised) each rank takes batch_size / world clips:
        shard="episodes" samples them from the rank's own slice of the training episodes;
        shard="batch" takes the rank's slice of one global batch drawn from a shared RNG (so K
        ranks see exactly the clips one process would). Only rank 0 logs and writes files.
        compile: a torch.compile backend ("inductor": `pretrain --compile`) for `HCLSM.compile_pixels` on the
        model and its EMA target; None: eager. channels_last (default: on CUDA without FSDP): the convolution
        weights in channels-last layout, which cuDNN's convolutions keep, so they skip their NCHW <-> NHWC
        conversions (small preset, H100, bf16, compiled: 4,212 training frames/s against 3,748 at batch 256,
        2026-12-22, benchmarks/NOTES.md). Checkpoints are the same either way: layout is not part of a state_dict's
        values."""
        self.world = dist.get_world_size() if dist.is_initialized() else 1
        self.rank = dist.get_rank() if dist.is_initialized() else 0
        if cfg.batch_size % self.world:
            raise ValueError(f"batch_size {cfg.batch_size} is not divisible by the world size {self.world}")
        if shard not in ("episodes", "batch"):
            raise ValueError(f"shard must be 'episodes' or 'batch', got {shard!r}")
        self.shard, self.full_train = shard, train
        if self.world > 1 and shard == "episodes":
            mine = train.episodes[self.rank::self.world]
            if len(mine) == 0:
                raise ValueError(f"rank {self.rank} has no training episodes: fewer episodes than ranks")
            train = train.subset(mine, cfg.clip_len)
        progress = progress and self.rank == 0
        self.cfg, self.train_set, self.val_set = cfg, train, val
        self.run_dir, self.steps, self.device = Path(run_dir), steps, torch.device(device)
        self.val_every, self.ckpt_every, self.val_batches, self.progress = val_every, ckpt_every, val_batches, progress
        self.bf16 = (self.device.type == "cuda") if bf16 is None else bf16
        # Trained weights drive some activations (exp(dt * A), saturated softmaxes) into denormal
        # floats, which made CPU steps 3.4x slower (measured 4.6 s -> 1.35 s per tiny step).
        torch.set_flush_denormal(True)
        torch.manual_seed(seed)
        self.model = HCLSM(cfg, train.normalizer).to(self.device)
        if channels_last is None:  # not under FSDP, which flattens the parameters into one buffer (untried there)
            channels_last = self.device.type == "cuda" and not fsdp
        if channels_last:
            self.model.to(memory_format=torch.channels_last)
        # the static scene for the foreground-weighted reconstruction: identical on every rank
        self.background = self.full_train.median_frame().to(self.device)
        if cfg.train_modules:  # the rest stays as loaded (AdamW skips parameters that get no gradient)
            names = [n.strip() for n in cfg.train_modules.split(",") if n.strip()]
            known = [n for n, _ in self.model.named_children()]
            if bad := sorted(set(names) - set(known)):
                raise ValueError(f"train_modules names {bad}, which the model does not have; choose from {known}")
            for n, module in self.model.named_children():
                module.requires_grad_(n in names)
        self.target = copy.deepcopy(self.model).requires_grad_(False)
        if compile:  # after the copy: a compiled module's wrapper is not what the target should copy
            self.model.compile_pixels(compile)
            self.target.compile_pixels(compile)
        self.engine = self.model  # what the loss is computed through: the model, or its DDP/FSDP wrapper
        if self.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            if fsdp:
                from torch.distributed.fsdp import FullyShardedDataParallel as FSDP

                self.engine = FSDP(self.model, device_id=self.device if ids else None, use_orig_params=True)
            else:
                self.engine = torch.nn.parallel.DistributedDataParallel(self.model, device_ids=ids,
                                                                        find_unused_parameters=True)
        self.fsdp = fsdp and self.world > 1
        decay = [p for n, p in self.model.named_parameters() if p.dim() >= 2]
        no_decay = [p for n, p in self.model.named_parameters() if p.dim() < 2]
        self.opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                                      {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, betas=(0.9, 0.98))
        self.rng = np.random.default_rng(seed)
        self.step = 0
        self.nonfinite = 0
        self.train_log: list[dict] = []
        self.val_log: list[dict] = []
        self.seed = seed
        self.time_budget_s = time_budget_s
        if len(train) == 0:
            raise ValueError("the training split has no clips: use more episodes or a shorter --clip-len")

    # ------------------------------------------------------------------ state
    def model_state(self) -> dict:
        if self.fsdp:
            from torch.distributed.fsdp import FullStateDictConfig, StateDictType
            from torch.distributed.fsdp import FullyShardedDataParallel as FSDP

            with FSDP.state_dict_type(self.engine, StateDictType.FULL_STATE_DICT,
                                      FullStateDictConfig(offload_to_cpu=True, rank0_only=True)):
                return self.engine.state_dict()
        return self.model.state_dict()

    def state_dict(self) -> dict:
        return {
            "format": FORMAT, "config": self.cfg.to_dict(), "normalizer": self.train_set.normalizer.to_dict(),
            "model": self.model_state(), "target": self.target.state_dict(), "optim": self.opt.state_dict(),
            "step": self.step, "steps": self.steps, "seed": self.seed, "nonfinite": self.nonfinite,
            "rng_numpy": self.rng.bit_generator.state, "rng_torch": torch.get_rng_state(),
            "rng_cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "train_log": self.train_log, "val_log": self.val_log,
            "train_episodes": self.full_train.episodes.tolist(), "val_episodes": self.val_set.episodes.tolist(),
        }

    def load_state_dict(self, ck: dict) -> None:
        if ck["config"] != self.cfg.to_dict():
            raise ValueError("the checkpoint's config differs from this run's; resume with the same preset/options")
        self.model.load_state_dict(ck["model"])
        self.target.load_state_dict(ck["target"])
        if not self.fsdp:  # FSDP keeps sharded optimiser state: it restarts its moments on resume
            self.opt.load_state_dict(ck["optim"])
        self.step, self.nonfinite = ck["step"], ck["nonfinite"]
        self.rng.bit_generator.state = ck["rng_numpy"]
        torch.set_rng_state(ck["rng_torch"])
        if ck.get("rng_cuda") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(ck["rng_cuda"])
        self.train_log, self.val_log = ck["train_log"], ck["val_log"]

    def save(self, name: str = "last.pt") -> Path:
        path = self.run_dir / name
        state = self.state_dict()  # every rank joins the FSDP gather; only rank 0 writes
        if self.rank == 0:
            save_atomic(state, path)
        return path

    def init_weights(self, state: dict) -> None:
        """Start from trained weights (fine-tuning, `pretrain --init`): the model and its EMA target take
        them; optimiser, schedule and step count start fresh. Every rank loads the same file."""
        load_weights(self.model, state, f"--init weights do not fit preset {self.cfg.preset_name!r}")
        self.target.load_state_dict(self.model.state_dict())

    @classmethod
    def resume(cls, run_dir: str | Path, train: PushTClips, val: PushTClips, steps: int | None = None, **kw) -> Trainer:
        ck = read(Path(run_dir) / "last.pt")
        cfg = HCLSMConfig.from_dict(ck["config"])
        tr = cls(cfg, train.subset(ck["train_episodes"], cfg.clip_len), val.subset(ck["val_episodes"], cfg.clip_len),
                 run_dir, steps or ck["steps"], seed=ck["seed"], **kw)
        tr.load_state_dict(ck)
        return tr

    # ------------------------------------------------------------------ loop
    def _batch(self, ds: PushTClips, rng: np.random.Generator, train: bool = False) -> dict:
        return self._draw(ds, rng, train) | {"background": self.background}

    def _draw(self, ds: PushTClips, rng: np.random.Generator, train: bool) -> dict:
        B = self.cfg.batch_size
        if train and self.world > 1:
            if self.shard == "batch":  # every rank draws the same global batch and keeps its slice
                idx = rng.integers(0, len(self.full_train), B)
                b = B // self.world
                return to_device(self.full_train.get_batch(idx[self.rank * b:(self.rank + 1) * b]), self.device)
            return to_device(ds.get_batch(rng.integers(0, len(ds), B // self.world)), self.device)
        return to_device(ds.get_batch(rng.integers(0, len(ds), B)), self.device)

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16)

    def train_step(self) -> dict:
        cfg = self.cfg
        stage = stage_at(self.step, self.steps, cfg)
        batch = self._batch(self.train_set, self.rng, train=True)
        lr = lr_at(self.step, self.steps, cfg)
        for g in self.opt.param_groups:
            g["lr"] = lr
        self.model.train()
        with self._autocast():
            out = self.engine(batch, self.target, stage)
        loss = out["total"]
        self.opt.zero_grad(set_to_none=True)
        if not torch.isfinite(loss):
            self.nonfinite += 1  # counted and reported; never silently hidden
        else:
            loss.backward()
            gnorm = (self.engine.clip_grad_norm_(cfg.grad_clip) if self.fsdp
                     else torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip))
            if torch.isfinite(gnorm):
                self.opt.step()
            else:
                self.nonfinite += 1
            out["grad_norm"] = gnorm
        ema_update(self.target, self.model, cfg.ema)
        # the multiplier belongs to the causal graph: it stays as loaded while the graph does not train
        if stage == 2 and "notears" in out and self.model.dynamics.causal.score[0].weight.requires_grad:
            self.model.dynamics.causal.update_multiplier(float(out["notears"]))
        self.step += 1
        row = {"step": self.step, "stage": stage, "lr": lr}
        row.update({k: float(out[k].detach()) for k in (*LOG_KEYS, "grad_norm") if k in out})
        self.train_log.append(row)
        return row

    def rate_probe(self) -> float:
        """Seconds of one stage-2 forward + backward on a training batch; no state changes.

        Runs it twice and times the second: the first compiles stage 2's kernels."""
        rng_state, torch_state = self.rng.bit_generator.state, torch.get_rng_state()
        batch = self._batch(self.train_set, np.random.default_rng(0))
        for _ in range(2):
            t0 = time.perf_counter()
            with self._autocast():
                out = compute_losses(self.model, self.target, batch, 2)
            out["total"].backward()
            self.opt.zero_grad(set_to_none=True)
            if self.device.type == "cuda":
                torch.cuda.synchronize()
            dt = time.perf_counter() - t0
        self.rng.bit_generator.state = rng_state
        torch.set_rng_state(torch_state)
        return dt

    @torch.no_grad()
    def validate(self) -> dict:
        self.model.eval()
        rng = np.random.default_rng(1234)  # the same validation clips every time
        rows = []
        ds = self.val_set if len(self.val_set) else self.train_set
        for _ in range(self.val_batches):
            with self._autocast():
                out = compute_losses(self.model, self.target, self._batch(ds, rng), 2)
            rows.append({k: float(out[k]) for k in LOG_KEYS if k in out})
        self.model.train()
        return {"step": self.step} | {k: float(np.mean([r[k] for r in rows if k in r])) for k in rows[0]}

    def fit(self, pause_after_s: float | None = None) -> TrainResult:
        """Train to `self.steps`. With `pause_after_s`, stop early once that many seconds have passed,
        with a checkpoint that `resume` continues exactly (the schedule stays fitted to `self.steps`):
        how a long run is cut into short leases of a machine that may be taken back."""
        from tqdm import tqdm

        if self.rank == 0:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            (self.run_dir / "config.json").write_text(json.dumps(self.cfg.to_dict(), indent=2))
        t0 = time.perf_counter()
        bar = tqdm(total=self.steps, initial=self.step, desc="pretrain", unit="step", disable=not self.progress)
        first, t10 = self.step, None
        while self.step < self.steps:
            row = self.train_step()
            if self.time_budget_s and self.step - first == 10:
                t10 = time.perf_counter()
            if self.time_budget_s and self.step - first == 30:
                # Fit the schedule (warmup, stage split, cosine) to the time budget once, early, so a
                # budgeted run still ends with a full schedule. The first steps pay one-off costs (CUDA
                # context, Triton JIT, autotuning; on an H100 they made a 270 s budget stop after 31 s),
                # so stage-1 speed is timed over steps 10-30; stage-2 steps cost more: rate_probe times one.
                per1 = (time.perf_counter() - t10) / 20
                t2 = self.rate_probe()
                f1 = self.cfg.stage1_fraction
                per_step = f1 * per1 + (1 - f1) * t2
                left = 0.95 * self.time_budget_s - (time.perf_counter() - t0)
                self.steps = max(self.step + 1, min(self.steps, self.step + int(left / per_step)))
                bar.total = self.steps
            bar.update(1)
            bar.set_postfix(stage=row["stage"], loss=f"{row['total']:.4f}", recon=f"{row['recon']:.4f}",
                            alive=f"{row['alive_slots']:.1f}")
            if (self.step % self.val_every == 0 or self.step == self.steps) and self.rank == 0:
                self.val_log.append(self.validate())
            pause = pause_after_s is not None and time.perf_counter() - t0 >= pause_after_s
            if self.step % self.ckpt_every == 0 or self.step == self.steps or pause:
                self.save()
                if self.rank == 0:
                    self.write_logs()
            if pause:
                break
        bar.close()
        if self.rank == 0:
            self.export(self.run_dir / "model.pt")
        return TrainResult(self.run_dir, self.step, self.train_log, self.val_log, self.nonfinite,
                           time.perf_counter() - t0)

    def export(self, path: Path) -> Path:
        """Model-only checkpoint (fp16 CPU weights, config, data stats): what `hclsm.load_pretrained` reads.

        CPU tensors, so a file trained on a GPU loads with a plain torch.load on a machine without one."""
        slim = {"format": FORMAT, "config": self.cfg.to_dict(), "normalizer": self.train_set.normalizer.to_dict(),
                "model": {k: (v.half() if v.is_floating_point() else v).cpu() for k, v in self.model_state().items()},
                "step": self.step, "val_log": self.val_log, "nonfinite": self.nonfinite}
        save_atomic(slim, path)
        return path

    # ------------------------------------------------------------------ outputs a person looks at
    def write_logs(self) -> None:
        for name, rows in (("train_log.csv", self.train_log), ("val_log.csv", self.val_log)):
            if not rows:
                continue
            keys = sorted({k for r in rows for k in r}, key=lambda k: (k != "step", k))
            with open(self.run_dir / name, "w", newline="") as f:
                w = csv.DictWriter(f, keys)
                w.writeheader()
                w.writerows(rows)
        try:
            self.plot_curves()
            self.plot_slots()
        except Exception as e:  # a plotting problem must never lose a checkpoint
            print(f"warning: could not draw figures: {e}")

    def plot_curves(self) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        keys = ("total", "recon", "pred_recon", "jepa", "reward", "alive_slots")
        fig, axes = plt.subplots(2, 3, figsize=(12, 6))
        for ax, k in zip(axes.flat, keys, strict=True):
            xs = [r["step"] for r in self.train_log if k in r]
            ax.plot(xs, [r[k] for r in self.train_log if k in r], lw=0.7, label="train")
            vx = [r["step"] for r in self.val_log if k in r]
            if vx:
                ax.plot(vx, [r[k] for r in self.val_log if k in r], "o-", ms=3, label="val")
            ax.set_title(k)
            ax.set_xlabel("step")
            if k != "alive_slots":
                ax.set_yscale("log")
            ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(self.run_dir / "loss_curves.png", dpi=100)
        plt.close(fig)

    @torch.no_grad()
    def plot_slots(self) -> None:
        from hclsm.eval.decomposition import plot_slot_masks

        ds = self.val_set if len(self.val_set) else self.train_set
        self.model.eval()
        plot_slot_masks(self.model, ds.get_batch([0])["frames"][:, 0], self.run_dir / "slot_masks.png")
        self.model.train()
