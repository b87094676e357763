"""The two-stage training objective.

Stage 1: reconstruction (x w_recon_stage1) + slot diversity + existence (structure first).
Stage 2 adds: JEPA prediction of the EMA target's slots (aligned by Hungarian matching on
features, not index to index), pixel reconstruction of predicted and open-loop imagined
slots, reward / agent / block-pose heads, event targets, and the causal graph's sparsity +
NOTEARS augmented-Lagrangian term. Everything is computed in fp32 on top of bf16 activations.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from hclsm.world_model.dynamics.hierarchy import DynState


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x (B, T, ...) over valid (B, T) entries."""
    m = mask.float().reshape(*mask.shape, *([1] * (x.dim() - mask.dim())))
    return (x.float() * m).sum() / (m.expand_as(x).sum() + 1e-6)


def foreground_weights(frames: torch.Tensor, w_fg: float, background: torch.Tensor | None = None) -> torch.Tensor:
    """Per-pixel loss weights (B, T, 1, H, W): 1 + w_fg where a pixel differs from the static scene.

    PushT's agent and block cover ~3% of the image; with plain MSE the decoder learned the table and
    goal and stopped there (recon plateaued at the background's error), so slots never had to find
    the objects. The static scene is the dataset's median frame (`background`, (3, H, W) in [0, 1],
    from the trainer; the same on every data-parallel rank), else the batch's median frame."""
    bg = background if background is not None else frames.flatten(0, 1).median(0).values
    fg = ((frames - bg).abs().amax(2, keepdim=True) > 0.15).float()
    return 1.0 + w_fg * fg


def weighted_mse(img: torch.Tensor, target: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(N, 3, H, W) x2, weights (N, 1, H, W) -> (N,) weighted mean squared error."""
    return (w * (img - target) ** 2).sum((1, 2, 3)) / (3 * w.sum((1, 2, 3)))


def mask_colour_spread(masks: torch.Tensor, rgb: torch.Tensor) -> torch.Tensor:
    """Alpha masks (B, N, H, W) and the slots' colours (B, N, 3, H, W) -> (B,): how far each pixel's colour in its
    slots is from the colour its slot paints on average, a mean over pixels weighted by alpha (sum over RGB).

    PushT's objects are each one colour, but reconstruction alone lets a slot claim pixels beside its object as long
    as it paints them the colour the table or the goal there has: the shipped decoder's block slot spreads so over
    the goal T and the agent, which FG-ARI counts against it. Zero when every slot paints one colour."""
    m = masks.float()[:, :, None]
    mass = m.sum((3, 4))  # (B, N, 1)
    mean = (m * rgb.float()).sum((3, 4)) / mass.clamp_min(1e-6)
    spread = (m * (rgb.float() - mean[..., None, None]) ** 2).sum((1, 2, 3, 4))
    return spread / mass.sum((1, 2))


def match_slots(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Permutation of target slots that best matches pred, per (B, T): (B, T, N, d) x2 -> index (B, T, N)."""
    cost = torch.cdist(pred.detach().float().flatten(0, 1), target.detach().float().flatten(0, 1)).cpu().numpy()
    idx = np.stack([linear_sum_assignment(c)[1] for c in cost])
    return torch.as_tensor(idx, device=pred.device).reshape(pred.shape[:3])


def slot_prediction_error(pred: torch.Tensor, target: torch.Tensor, space: str) -> torch.Tensor:
    """(..., N, d) predicted and target slots -> (...) mean error: squared error of layer-normed vectors
    ("layer_norm") or squared error relative to the target's mean square ("raw", see HCLSMConfig.jepa_space)."""
    pred, target = pred.float(), target.float()
    if space == "layer_norm":
        return ((F.layer_norm(pred, pred.shape[-1:]) - F.layer_norm(target, target.shape[-1:])) ** 2).mean((-1, -2))
    return ((pred - target) ** 2).mean((-1, -2)) / target.square().mean((-1, -2)).clamp_min(1e-8)


def gather_slots(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    return torch.gather(x, 2, idx[..., None].expand(*idx.shape, x.shape[-1]))


def slots_owning_pixels(masks: torch.Tensor, min_pixels: int, alive: torch.Tensor | None = None) -> torch.Tensor:
    """(B, N, H, W) alpha masks -> (B, N) bool: the slot is the argmax at >= min_pixels pixels.

    With alive (B, N), the argmax is of the masks without the decoder's log p_alive term (the masks are a
    softmax over slots of alpha logit + log p_alive, so log mask - log p_alive is the alpha logit up to a
    per-pixel constant): who would own each pixel if every slot were alive."""
    score = masks
    if alive is not None:  # the decoder's own clamps, so a dead slot's logit is recovered exactly
        score = masks.clamp_min(1e-30).log() - alive.float().clamp_min(1e-4).log()[..., None, None]
    owner = score.argmax(1).flatten(1)  # (B, H*W)
    # scatter-add, not one_hot(...).sum: one_hot builds a (B, H*W, N) int64 tensor (113 MB per small-preset batch)
    counts = torch.zeros(owner.shape[0], masks.shape[1], dtype=torch.int32, device=masks.device)
    counts.scatter_add_(1, owner, torch.ones_like(owner, dtype=torch.int32))  # (B, N)
    return counts >= min_pixels


def slots_needed(masks: torch.Tensor, rgb: torch.Tensor, alive: torch.Tensor, min_pixels: int,
                 change: float) -> torch.Tensor:
    """(B, N, H, W) alpha masks, (B, N, 3, H, W) slot colours, (B, N) alive -> (B, N) bool: the slot belongs to a
    smallest set of slots that still paints the frame as all of them do.

    Two slots that paint the same thing (the shipped model splits the white table between two) each own
    thousands of argmax pixels, so `slots_owning_pixels` keeps both alive; leaving either out changes nothing.
    Greedily, the slot owning the fewest pixels first, each slot is dropped when the image painted without it
    and the slots already dropped differs from the full image by more than `change` (any channel, colours in
    [0, 1]) at fewer than min_pixels pixels. Masks are read as if every slot were alive (as in
    `slots_owning_pixels(..., alive)`), so a slot that starts to die is not judged by its own fading."""
    score = masks.float().clamp_min(1e-30).log() - alive.float().clamp_min(1e-4).log()[..., None, None]
    score = score - score.amax(1, keepdim=True)  # (B, N, H, W), exp() cannot overflow
    weight = score.exp()
    rgb = rgb.float()

    def paint(keep: torch.Tensor) -> torch.Tensor:  # keep (B, N) float -> (B, 3, H, W)
        w = weight * keep[..., None, None]
        return (w[:, :, None] * rgb).sum(1) / w.sum(1, keepdim=True).clamp_min(1e-12)

    keep = torch.ones(masks.shape[:2], device=masks.device)
    full = paint(keep)
    owned = torch.zeros_like(keep).scatter_add_(1, score.argmax(1).flatten(1), torch.ones_like(score[:, 0].flatten(1)))
    rows = torch.arange(keep.shape[0], device=masks.device)
    for k in owned.argsort(1).T:  # (B,) each frame's next slot, fewest owned pixels first
        trial = keep.clone()
        trial[rows, k] = 0.0
        moved = ((paint(trial) - full).abs().amax(1) > change).flatten(1).sum(1)  # (B,)
        drop = (moved < min_pixels) & (trial.sum(1) > 0)
        keep = torch.where(drop[:, None], trial, keep)
    return keep > 0


def diversity(slots: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
    """Squared cosine similarity between different alive slots, averaged per frame, then over frames
    (a mean over samples, so data-parallel halves average to the full batch's value)."""
    z = F.normalize(slots.float(), dim=-1)
    sim = z @ z.transpose(-1, -2)
    w = alive[..., :, None] * alive[..., None, :]
    eye = torch.eye(slots.shape[-2], device=slots.device)
    w = w * (1 - eye)
    return ((w * sim * sim).sum((-1, -2)) / (w.sum((-1, -2)) + 1e-6)).mean()


def pose_target(env_state: torch.Tensor) -> torch.Tensor:
    """env_state (..., 10) -> block (x/256 - 1, y/256 - 1, cos, sin)."""
    xy = env_state[..., :2] / 256.0 - 1.0
    a = env_state[..., 2]
    return torch.cat([xy, torch.cos(a)[..., None], torch.sin(a)[..., None]], -1).float()


def frame_pose_loss(decoder, slots, poses, weights: torch.Tensor | None = None) -> torch.Tensor:
    """How far the frame of each slot (B, N, d) is from the block's pose (B, 4): the squared position error in the
    image's [-1, 1] plus 1 - cos of the heading error, a mean over slots, or with `weights` (B, N) (e.g.
    `block_slot_weights`: the slots that paint the block) their weighted mean."""
    raw = decoder.frame(slots.flatten(0, 1)).float()
    target = poses.repeat_interleave(slots.shape[1], 0)
    heading = torch.nn.functional.normalize(raw[:, 2:4], dim=1, eps=1e-6)
    per = ((torch.tanh(raw[:, :2]) - target[:, :2]) ** 2).sum(1) + 1 - (heading * target[:, 2:]).sum(1)
    if weights is None:
        return per.mean()
    w = weights.flatten().float()
    return (per * w).sum() / w.sum().clamp_min(1e-6)


def compute_losses(model, target, batch: dict, stage: int) -> dict:
    """batch: frames (B,T,3,96,96) uint8, actions (B,T,2), mask (B,T), reward (B,T), agent_pos (B,T,2),
    optional env_state (B,T,10). Returns a dict of scalar tensors with 'total'."""
    cfg = model.cfg
    frames = model._frames(batch["frames"])
    B, T = frames.shape[:2]
    mask = batch["mask"]
    actions = batch["actions"].float()
    enc = model.encode_sequence(frames, actions[:, : T - 1], need_state=False)
    slots, alive_logits = enc["slots"], enc["alive_logits"]
    alive = torch.sigmoid(alive_logits.float())
    out = {}

    # --- reconstruction of every observed frame, foreground pixels weighted up
    bg = batch["background"].float() / 255.0 if "background" in batch else None
    wpix = foreground_weights(frames, cfg.w_foreground, bg)
    image, masks, rgb = model.decoder(slots.flatten(0, 1), alive.flatten(0, 1))
    recon = weighted_mse(image, frames.flatten(0, 1), wpix.flatten(0, 1)).reshape(B, T)
    out["recon"] = masked_mean(recon, mask)
    # --- existence: a slot is "used" when it is the most visible slot (argmax of the alpha masks) at
    # >= cfg.min_owned_pixels pixels; learned death. A soft-mask share would keep every slot alive
    # (each one always holds a little of every pixel); the agent owns ~28 of the 9,216 pixels.
    if cfg.existence_target == "needed":
        used = slots_needed(masks.detach(), rgb.detach(), alive.detach().flatten(0, 1), cfg.min_owned_pixels,
                            cfg.needed_change)
    else:
        unbiased = alive.detach().flatten(0, 1) if cfg.existence_target == "unbiased" else None
        used = slots_owning_pixels(masks.detach(), cfg.min_owned_pixels, unbiased)
    used = used.float().reshape(B, T, -1)
    out["existence"] = masked_mean(F.binary_cross_entropy_with_logits(alive_logits.float(), used, reduction="none"),
                                   mask)
    out["diversity"] = diversity(slots, alive.detach())
    out["alive_slots"] = (alive > cfg.alive_threshold).float().sum(-1).mean().detach()

    # heads on posteriors (agent position is visible in every frame)
    feats = model._features(slots, alive.detach())
    has_pose = "env_state" in batch

    def head_errors(f: torch.Tensor, t0: int, t1: int) -> torch.Tensor:
        """(B, t1-t0) squared errors of the agent (+ block-pose) heads on features f of frames t0..t1-1."""
        err = ((model.agent_head(f).float() - batch["agent_pos"][:, t0:t1].float()) ** 2).mean(-1)
        if has_pose:
            err = err + ((model.pose_head(f).float() - pose_target(batch["env_state"][:, t0:t1])) ** 2).mean(-1)
        return err

    out["agent"] = masked_mean(((model.agent_head(feats).float() - batch["agent_pos"].float()) ** 2).mean(-1), mask)
    w_exist = cfg.w_existence if stage >= cfg.existence_from_stage else 0.0
    total = cfg.w_recon_stage1 * out["recon"] + cfg.w_diversity * out["diversity"] + w_exist * out["existence"]
    total = total + cfg.w_agent * out["agent"]
    if has_pose:
        out["pose"] = masked_mean(((model.pose_head(feats).float() - pose_target(batch["env_state"])) ** 2).mean(-1),
                                  mask)
        total = total + cfg.w_pose * out["pose"]
        if cfg.w_frame_pose > 0:  # every slot's frame at every valid (B, T) towards that frame's block pose
            m = mask.flatten()[:, None].expand(-1, slots.shape[2])
            out["frame_pose"] = frame_pose_loss(model.decoder, slots.flatten(0, 1),
                                                pose_target(batch["env_state"]).flatten(0, 1), m)
            total = total + cfg.w_frame_pose * out["frame_pose"]

    if stage >= 2 and T > 1:
        # The guard against collapse: with gradients from the prediction terms, slots that all carry the
        # same vector are the easiest to predict, and on the small preset the slots' squared cosine
        # similarity jumped from 0.02 to 0.95 within 50 steps of stage 2 (checkpoints/MODEL_CARD.md).
        z_dyn = slots if cfg.dyn_grad_to_slots else slots.detach()
        dyn = model.dynamics.sequence(z_dyn[:, :-1], alive[:, :-1].detach(), actions[:, :-1])
        pred = dyn["pred"]  # predictions of slots 1..T-1
        m_next = mask[:, 1:] & mask[:, :-1]
        if cfg.jepa_target == "posterior":
            tgt = slots[:, 1:].detach()
        else:
            with torch.no_grad():  # EMA target slots, started from the online posteriors (identity aligned)
                tt = target.perception(frames[:, 1:].flatten(0, 1))
                tgt, _ = target.slot_attention(tt, slots[:, 1:].detach().flatten(0, 1), 1)
                tgt = tgt.reshape(B, T - 1, *tgt.shape[1:])
        idx = match_slots(pred, tgt)
        tgt = gather_slots(tgt, idx)
        out["jepa"] = masked_mean(slot_prediction_error(pred, tgt, cfg.jepa_space), m_next)
        pred_alive = model.alive_probs(pred)
        p_img, _, _ = model.decoder(pred.flatten(0, 1), pred_alive.flatten(0, 1))
        out["pred_recon"] = masked_mean(
            weighted_mse(p_img, frames[:, 1:].flatten(0, 1), wpix[:, 1:].flatten(0, 1)).reshape(B, T - 1), m_next)
        # rewards: next.reward at row t is the coverage after action t, i.e. of state t+1
        f_post = feats if cfg.dyn_grad_to_slots else feats.detach()  # a stage-2 term: the guard covers it too
        r_post = torch.sigmoid(model.reward_head(f_post[:, 1:]).squeeze(-1).float())
        r_pred = torch.sigmoid(model.reward_head(model._features(pred, pred_alive)).squeeze(-1).float())
        r_tgt = batch["reward"][:, :-1].float()
        out["reward"] = masked_mean((r_post - r_tgt) ** 2 + (r_pred - r_tgt) ** 2, m_next)
        # events: the steps where the scene changes most (top quarter of the clip) are events
        with torch.no_grad():
            change = (slots[:, 1:] - slots[:, :-1]).float().norm(dim=-1).mean(-1)
            thresh = torch.quantile(change, 0.75, dim=1, keepdim=True)
            ev_tgt = torch.cat([torch.zeros(B, 1, device=change.device), (change >= thresh).float()], 1)[:, :-1]
        out["event"] = masked_mean(F.binary_cross_entropy_with_logits(dyn["events"].float(), ev_tgt, reduction="none"),
                                   m_next)
        causal, h = model.dynamics.causal.loss(dyn["edges"].flatten(0, 1), cfg.w_causal_l1)
        out["causal"], out["notears"] = causal, h
        total = total + cfg.w_jepa * out["jepa"] + cfg.w_pred_recon * out["pred_recon"] + cfg.w_reward * out["reward"]
        total = total + cfg.w_event * out["event"] + causal
        # --- open-loop imagination: the last k steps from the dynamics state after T-1-k observed steps
        k = min(cfg.rollout_steps, T - 2)
        if k >= 1:
            c = T - 1 - k  # observed steps consumed before imagining
            ctx = model.dynamics.sequence(z_dyn[:, :c], alive[:, :c].detach(), actions[:, :c])
            st: DynState = ctx["state"]
            z, a_prob = ctx["pred"][:, -1], model.alive_probs(ctx["pred"][:, -1])
            imgs, zs, probs = [], [], []
            for j in range(k):
                z, st, _, _ = model.dynamics.step(z, a_prob, actions[:, c + j], st)
                a_prob = model.alive_probs(z)
                imgs.append(model.decoder(z, a_prob)[0])
                zs.append(z)
                probs.append(a_prob)
            imgs, zs, probs = torch.stack(imgs, 1), torch.stack(zs, 1), torch.stack(probs, 1)  # (B, k, ...)
            real = frames[:, c + 1: c + 1 + k]
            m_roll = mask[:, c + 1: c + 1 + k]
            err = weighted_mse(imgs.flatten(0, 1), real.flatten(0, 1), wpix[:, c + 1: c + 1 + k].flatten(0, 1))
            out["rollout_recon"] = masked_mean(err.reshape(B, k), m_roll)
            total = total + cfg.w_pred_recon * out["rollout_recon"]
            if cfg.w_rollout_jepa > 0:  # imagined slots vs the targets (jepa_target) of the frames they imagine
                tgt_r = tgt[:, c: c + k]
                tgt_r = gather_slots(tgt_r, match_slots(zs, tgt_r))
                out["rollout_jepa"] = masked_mean(slot_prediction_error(zs, tgt_r, cfg.jepa_space), m_roll)
                total = total + cfg.w_rollout_jepa * out["rollout_jepa"]
            if cfg.w_imagined_heads > 0:  # the heads (and so the planner's costs) must read imagined states
                e1 = head_errors(model._features(pred, pred_alive.detach()), 1, T)
                e2 = head_errors(model._features(zs, probs.detach()), c + 1, c + 1 + k)
                out["imagined_heads"] = 0.5 * (masked_mean(e1, m_next) + masked_mean(e2, m_roll))
                total = total + cfg.w_imagined_heads * out["imagined_heads"]
    else:
        total = total + 0.0 * sum(p.sum() for p in model.dynamics.parameters())  # keep DDP's graph complete
    out["total"] = total
    return out
