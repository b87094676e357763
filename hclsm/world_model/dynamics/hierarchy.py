"""The dynamics hierarchy: relation graph + L0 SSMs (per object and global) + L1 events + L2 goal.

Sequence mode (`sequence`) runs the whole clip in parallel (selective scan, masked attention);
recurrent mode (`step`) advances one step from a `DynState`. Both compute the same predictions
for the same inputs (tests). Given slots z_t and action a_t, both predict z_{t+1}.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from hclsm.config import HCLSMConfig
from hclsm.world_model.causal import CausalGraph
from hclsm.world_model.dynamics.events import EventDetector, EventTransformer
from hclsm.world_model.dynamics.goal import GoalCompressor
from hclsm.world_model.dynamics.ssm import SelectiveSSM
from hclsm.world_model.relation import RelationGraph


@dataclass
class DynState:
    h_obj: torch.Tensor  # (B*N, d_inner, S)
    h_glob: torch.Tensor  # (B, d_inner, S)
    hist: torch.Tensor  # (B, L, d) pooled inputs of the last L <= history steps (L1/L2 context)
    hist_ev: torch.Tensor  # (B, L) event logits of those steps (cached so a step computes only its own)
    # (B, L) bool: which history entries are real. None = all. A batch whose rows have histories of
    # different lengths (a vector env after one env's autoreset) left-pads the shorter ones; padded
    # entries are masked everywhere, so each row computes what it would alone (tests).
    hist_valid: torch.Tensor | None = None

    def valid(self) -> torch.Tensor:
        """(B, L) bool, all True when hist_valid is None."""
        if self.hist_valid is not None:
            return self.hist_valid
        return torch.ones(self.hist.shape[:2], dtype=torch.bool, device=self.hist.device)

    def padded(self, length: int) -> DynState:
        """The same state with its history left-padded to `length` entries, the padding marked invalid.
        Every later step then sees a (B, length) history (the window slides), so a compiled or
        graph-captured step meets one shape instead of one per history length; the predictions are
        the same (padding is masked everywhere; tests)."""
        k = length - self.hist.shape[1]
        if k <= 0:
            return self
        B, _, d = self.hist.shape
        return DynState(self.h_obj, self.h_glob, torch.cat([self.hist.new_zeros(B, k, d), self.hist], 1),
                        torch.cat([self.hist_ev.new_zeros(B, k), self.hist_ev], 1),
                        torch.cat([torch.zeros(B, k, dtype=torch.bool, device=self.hist.device), self.valid()], 1))

    def valid_after(self, steps: int) -> torch.Tensor | None:
        """hist_valid once `steps` new (always real) entries are appended; None while every entry is real."""
        if self.hist_valid is None:
            return None
        new = torch.ones(self.hist_valid.shape[0], steps, dtype=torch.bool, device=self.hist_valid.device)
        return torch.cat([self.hist_valid, new], 1)


def pool(z: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
    """Alive-weighted mean over slots: (..., N, d), (..., N) -> (..., d)."""
    w = alive.to(z.dtype)[..., None]
    return (w * z).sum(-2) / (w.sum(-2) + 1e-4)


class Dynamics(nn.Module):
    def __init__(self, cfg: HCLSMConfig):
        super().__init__()
        d = cfg.d_slot
        self.cfg = cfg
        self.action = nn.Sequential(nn.Linear(cfg.d_action, d), nn.GELU(), nn.Linear(d, d))
        self.causal = CausalGraph(d, cfg.gumbel_tau)
        self.relation = RelationGraph(d, cfg.gnn_chunk)
        self.obj_ssm = SelectiveSSM(d, cfg.ssm_expand, cfg.ssm_state, cfg.use_reference_ssm)
        self.glob_ssm = SelectiveSSM(d, cfg.ssm_expand, cfg.ssm_state, cfg.use_reference_ssm)
        self.events = EventDetector(d)
        self.event_tf = EventTransformer(d, cfg.n_heads, cfg.event_layers)
        self.goal = GoalCompressor(d, cfg.n_heads, cfg.goal_queries, cfg.goal_layers)
        self.mix = nn.Linear(3 * d, d)
        self.head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, 2 * d), nn.GELU(), nn.Linear(2 * d, d))

    def _inputs(self, z, alive, a, sample: bool = True):
        """z (..., N, d), alive (..., N), a (..., 2) -> per-object input u, pooled p, edge probs."""
        shape = z.shape
        zf, af = z.reshape(-1, *shape[-2:]), alive.reshape(-1, shape[-2])
        p_edge = self.causal.probs(zf)
        gates = self.causal.sample(p_edge) if sample else p_edge
        rel = self.relation(zf, gates.to(z.dtype), af)
        act = self.action(a.to(z.dtype)).reshape(-1, 1, shape[-1])
        u = zf + rel + act
        return u.reshape(shape), pool(u, af).reshape(*shape[:-2], shape[-1]), p_edge.reshape(*shape[:-1], shape[-2])

    def _context(self, hist: torch.Tensor, valid: torch.Tensor | None = None):
        """hist (B, L, d) pooled inputs, valid (B, L) bool or None -> (event logits (B, L), event context
        (B, L, d), goal context (B, L, d)), causal in L; entries where valid is False are never attended."""
        ev = self.events(hist, valid)
        ctx_e = self.event_tf(hist, ev > 0 if valid is None else (ev > 0) & valid)
        ctx_g = self.goal(hist, valid)
        return ev, ctx_e, ctx_g

    def _predict(self, z, obj, glob, ctx_e, ctx_g):
        h = obj + self.mix(torch.cat([glob, ctx_e, ctx_g], -1))[..., None, :]
        return z + self.head(h)

    def sequence(self, z: torch.Tensor, alive: torch.Tensor, a: torch.Tensor, state: DynState | None = None):
        """z (B, T, N, d), alive (B, T, N), a (B, T, 2) -> dict(pred (B,T,N,d) = z_{t+1}, events (B,T),
        edges (B,T,N,N), state after the last step). Needs T + history-so-far <= cfg.history."""
        B, T, N, d = z.shape
        u, p, edges = self._inputs(z, alive, a)
        h_obj = state.h_obj if state is not None else None
        h_glob = state.h_glob if state is not None else None
        obj, h_obj = self.obj_ssm(u.transpose(1, 2).reshape(B * N, T, d), h_obj)
        obj = obj.reshape(B, N, T, d).transpose(1, 2)
        glob, h_glob = self.glob_ssm(p, h_glob)
        hist = p if state is None else torch.cat([state.hist, p], 1)
        if hist.shape[1] > self.cfg.history:
            raise ValueError(f"sequence of {hist.shape[1]} steps exceeds history={self.cfg.history}; use step()")
        valid = state.valid_after(T) if state is not None else None
        ev, ctx_e, ctx_g = self._context(hist, valid)
        ev, ctx_e, ctx_g = ev[:, -T:], ctx_e[:, -T:], ctx_g[:, -T:]
        pred = self._predict(z, obj, glob, ctx_e, ctx_g)
        hist_ev = ev if state is None else torch.cat([state.hist_ev, ev], 1)
        return {"pred": pred, "events": ev, "edges": edges,
                "state": DynState(h_obj, h_glob, hist, hist_ev, valid)}

    def initial_state(self, batch: int, device) -> DynState:
        N, d = self.cfg.n_slots, self.cfg.d_slot
        return DynState(self.obj_ssm.initial_state(batch * N, device), self.glob_ssm.initial_state(batch, device),
                        torch.zeros(batch, 0, d, device=device), torch.zeros(batch, 0, device=device))

    def step(self, z: torch.Tensor, alive: torch.Tensor, a: torch.Tensor, state: DynState, sample: bool = True,
             check_finite: bool = True):
        """z (B, N, d), alive (B, N), a (B, 2) -> (z_next (B, N, d), new state, event logit (B,), edges (B,N,N)).
        sample=False uses the expected causal graph instead of Gumbel samples (also in training mode);
        check_finite=False skips the SSMs' per-step NaN checks (a device sync each on a GPU)."""
        B, N, d = z.shape
        u, p, edges = self._inputs(z, alive, a, sample)
        obj, h_obj = self.obj_ssm.step(u.reshape(B * N, d), state.h_obj, check_finite)
        glob, h_glob = self.glob_ssm.step(p, state.h_glob, check_finite)
        # keep the last history - 1 entries, then append: the new history is a fresh contiguous tensor
        # of at most `history` entries (a slice of a longer one would change strides, and so recompile
        # a compiled step, once the window is full)
        first = max(0, state.hist.shape[1] - (self.cfg.history - 1))
        past, past_ev = state.hist[:, first:], state.hist_ev[:, first:]
        hist = torch.cat([past, p[:, None]], 1)
        valid = None
        if state.hist_valid is not None:
            new = torch.ones(B, 1, dtype=torch.bool, device=state.hist_valid.device)
            valid = torch.cat([state.hist_valid[:, first:], new], 1)
        ev, ctx_e, ctx_g = self._context_last(hist, past_ev, valid)
        hist_ev = torch.cat([past_ev, ev[:, None].to(past_ev.dtype)], 1)
        pred = self._predict(z, obj.reshape(B, N, d), glob, ctx_e, ctx_g)
        return pred, DynState(h_obj, h_glob, hist, hist_ev, valid), ev, edges

    def _context_last(self, hist: torch.Tensor, past_ev: torch.Tensor, valid: torch.Tensor | None = None):
        """The last step's (event logit (B,), event context (B, d), goal context (B, d)) in O(window) work.

        Same values as `_context(hist, valid)[:, -1]` (tests): the event detector's receptive field is
        8 steps, earlier event logits come from the cache, and with one L1 layer only the last query
        of the event and goal attention is needed.
        """
        if len(self.event_tf.layers) > 1:  # deeper L1 needs every position of the lower layers
            ev, ctx_e, ctx_g = self._context(hist, valid)
            return ev[:, -1], ctx_e[:, -1], ctx_g[:, -1]
        ev = self.events(hist[:, -8:], None if valid is None else valid[:, -8:])[:, -1]
        events = torch.cat([past_ev > 0, (ev > 0)[:, None]], 1)  # (B, L)
        if valid is not None:
            events = events & valid
        events[:, -1] = True  # a step always sees itself
        layer = self.event_tf.layers[0]
        x = hist[:, -1:]
        kv = layer.norm1(hist)
        att = layer.self_attn(layer.norm1(x), kv, kv, key_padding_mask=~events, need_weights=False)[0]
        x = x + att
        x = x + layer.linear2(layer.activation(layer.linear1(layer.norm2(x))))
        ctx_e = x[:, 0]
        g = self.goal
        K, d = g.queries.shape
        q = g.queries[None].expand(hist.shape[0], K, d)
        kvg = g.norm(hist)
        pad = None if valid is None else ~valid
        for attn in g.attn:
            q = q + attn(q, kvg, kvg, key_padding_mask=pad, need_weights=False)[0]
        return ev, ctx_e, g.out(q.reshape(hist.shape[0], K * d))
