"""HCLSM (tiny preset): shapes, causality in time, equivariance, graph pieces, interface, bad input."""

import math

import pytest
import torch

from hclsm.config import HCLSMConfig
from hclsm.world_model.causal import notears
from hclsm.world_model.dynamics.events import causal_event_mask
from hclsm.world_model.losses import compute_losses, mask_colour_spread, slots_needed, slots_owning_pixels
from hclsm.world_model.model import HCLSM
from hclsm.world_model.relation import RelationGraph

CFG = HCLSMConfig.preset("tiny")


def _model(seed=0, **kw):
    torch.manual_seed(seed)
    return HCLSM(CFG.replace(**kw) if kw else CFG).eval()


def _batch(B=2, T=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "frames": torch.randint(0, 256, (B, T, 3, 96, 96), generator=g, dtype=torch.uint8),
        "actions": torch.rand(B, T, 2, generator=g) * 2 - 1,
        "mask": torch.ones(B, T, dtype=torch.bool),
        "reward": torch.rand(B, T, generator=g),
        "agent_pos": torch.rand(B, T, 2, generator=g) * 2 - 1,
        "env_state": torch.rand(B, T, 10, generator=g, dtype=torch.float64) * 300,
    }


def test_shapes_through_every_layer():
    m, b = _model(), _batch()
    N, d = CFG.n_slots, CFG.d_slot
    frames = b["frames"].float() / 255
    tok = m.perception(frames[:, 0])
    assert tok.shape == (2, 144, d)
    slots, attn = m.slot_attention(tok, m.slot_attention.initial(2), 2)
    assert slots.shape == (2, N, d) and attn.shape == (2, N, 144)
    assert torch.allclose(attn.sum(1), torch.ones(2, 144), atol=1e-5)
    img, masks, rgb = m.decoder(slots, torch.ones(2, N))
    assert img.shape == (2, 3, 96, 96) and masks.shape == (2, N, 96, 96) and rgb.shape == (2, N, 3, 96, 96)
    assert torch.allclose(masks.sum(1), torch.ones(2, 96, 96), atol=1e-5)
    enc = m.encode_sequence(frames, b["actions"][:, :4])
    assert enc["slots"].shape == (2, 5, N, d) and enc["alive_logits"].shape == (2, 5, N)
    seq = m.dynamics.sequence(enc["slots"], torch.ones(2, 5, N), b["actions"])
    assert seq["pred"].shape == (2, 5, N, d) and seq["events"].shape == (2, 5) and seq["edges"].shape == (2, 5, N, N)
    st = m.observe(b["frames"], b["actions"])
    traj = m.imagine(st, torch.zeros(2, 7, 2))
    assert traj.slots.shape == (2, 7, N, d) and traj.alive.shape == (2, 7, N)
    assert m.reward(st).shape == (2,) and m.reward(traj).shape == (2, 7)
    assert m.render(st).shape == (2, 3, 96, 96)
    assert m.agent_position(st).shape == (2, 2) and m.block_pose(traj).shape == (2, 7, 4)


@pytest.mark.parametrize("track_init", ["prediction", "previous"])
def test_no_output_depends_on_the_future(track_init):
    m, b = _model(track_init=track_init), _batch(T=6)
    frames = b["frames"].float() / 255
    k = 2
    f2, a2 = frames.clone(), b["actions"].clone()
    f2[:, k + 1:] = torch.rand_like(f2[:, k + 1:])
    a2[:, k + 1:] = -a2[:, k + 1:]
    with torch.no_grad():
        e1, e2 = m.encode_sequence(frames, b["actions"][:, :5]), m.encode_sequence(f2, a2[:, :5])
        assert torch.equal(e1["slots"][:, : k + 1], e2["slots"][:, : k + 1])
        assert not torch.allclose(e1["slots"][:, k + 1:], e2["slots"][:, k + 1:])
        alive = torch.ones(2, 6, CFG.n_slots)
        s1 = m.dynamics.sequence(e1["slots"], alive, b["actions"])
        z2 = e1["slots"].clone()
        z2[:, k + 1:] += torch.randn_like(z2[:, k + 1:])
        s2 = m.dynamics.sequence(z2, alive, a2)
        for key in ("pred", "events"):
            assert torch.allclose(s1[key][:, : k + 1], s2[key][:, : k + 1], atol=1e-6), key
        assert not torch.allclose(s1["pred"][:, k + 1:], s2["pred"][:, k + 1:])


def test_tracking_starts_from_the_prediction_or_from_the_previous_slots():
    """track_init="previous": the posteriors never see the dynamics, so the actions cannot change them."""
    b = _batch(T=4)
    frames, flipped = b["frames"].float() / 255, -b["actions"][:, :3]
    with torch.no_grad():
        for track_init, same in (("prediction", False), ("previous", True)):
            m = _model(track_init=track_init)
            s1 = m.encode_sequence(frames, b["actions"][:, :3])["slots"]
            s2 = m.encode_sequence(frames, flipped)["slots"]
            assert torch.equal(s1[:, 0], s2[:, 0])
            assert torch.allclose(s1, s2) == same, track_init
    with pytest.raises(ValueError, match="track_init must be 'prediction' or 'previous', got 'dynamics'"):
        _model(track_init="dynamics")


def test_dynamics_are_slot_permutation_equivariant():
    m = _model()
    g = torch.Generator().manual_seed(1)
    z = torch.randn(2, 4, CFG.n_slots, CFG.d_slot, generator=g)
    alive = torch.rand(2, 4, CFG.n_slots, generator=g)
    a = torch.rand(2, 4, 2, generator=g)
    perm = torch.tensor([2, 0, 3, 1])
    with torch.no_grad():
        p1 = m.dynamics.sequence(z, alive, a)
        p2 = m.dynamics.sequence(z[:, :, perm], alive[:, :, perm], a)
    assert torch.allclose(p1["pred"][:, :, perm], p2["pred"], atol=1e-5)
    assert torch.allclose(p1["edges"][:, :, perm][:, :, :, perm], p2["edges"], atol=1e-6)


def test_chunked_relation_graph_equals_unchunked():
    torch.manual_seed(0)
    g = RelationGraph(16, chunk=5)
    o, alive = torch.randn(3, 37, 16), torch.rand(3, 37)
    gates = torch.rand(3, 37, 37)
    assert torch.allclose(g(o, gates, alive, chunked=True), g(o, gates, alive, chunked=False), atol=1e-5)


def test_factored_edge_mlps_equal_the_literal_pairwise_mlps():
    # the relation graph and the causal scorer split their first layer into per-node terms and
    # (relation) apply the second after the sum over senders; both must equal the MLP on each pair
    from hclsm.world_model.causal import CausalGraph

    torch.manual_seed(0)
    o, alive, gates = torch.randn(3, 7, 16, dtype=torch.float64), torch.rand(3, 7, dtype=torch.float64), \
        torch.rand(3, 7, 7, dtype=torch.float64)
    g = RelationGraph(16).double()
    for src in (slice(0, 7), slice(2, 5)):
        assert torch.allclose(g.messages(o, gates, alive, src), g.messages_reference(o, gates, alive, src), atol=1e-12)
    c = CausalGraph(16).double()
    src, dst = torch.broadcast_tensors(o[:, :, None], o[:, None, :])
    literal = torch.sigmoid(c.score(torch.cat([src, dst], -1)).squeeze(-1)) * (1 - torch.eye(7, dtype=o.dtype))
    assert torch.allclose(c.probs(o).double(), literal, atol=1e-6)  # probs are returned in fp32


def test_notears_is_zero_on_a_dag_and_positive_on_a_cycle():
    dag = torch.tensor([[0, 0.9, 0.5], [0, 0, 0.7], [0, 0, 0]])
    cyc = dag.clone()
    cyc[2, 0] = 0.8
    assert abs(float(notears(dag))) < 1e-6
    assert float(notears(cyc)) > 0.01


def test_event_mask_is_causal_and_never_empty():
    ev = torch.tensor([[False, True, False, False, True]])
    m = causal_event_mask(ev)[0]
    assert m.any(-1).all()  # every query may attend somewhere (the paper's NaN)
    assert not m.triu(1).any()  # never the future
    assert m[3].tolist() == [False, True, False, True, False]


def test_a_slot_is_used_only_where_it_owns_pixels_not_a_soft_share():
    # slot 0 owns the background, slot 1 a 3x3 "agent" (9 px), slot 2 is everywhere but never the
    # largest (a soft 20% share, which the old share rule counted as used), slot 3 owns 4 px.
    logits = torch.zeros(1, 4, 96, 96)
    logits[0, 0] = 3.0
    logits[0, 2] = 2.0
    logits[0, 1, 10:13, 10:13] = 9.0
    logits[0, 3, 50:52, 50:52] = 9.0
    masks = logits.softmax(1)
    assert masks[0, 2].mean() > 0.2
    assert slots_owning_pixels(masks, 8).tolist() == [[True, True, False, False]]
    assert slots_owning_pixels(masks, 4).tolist() == [[True, True, False, True]]
    # a dying slot (p_alive 1e-4) loses its patch in the rendered masks, which would teach it to die;
    # the unbiased target asks who would own the pixel if it were alive and keeps it
    alive = torch.tensor([[1.0, 1e-4, 1.0, 1.0]])
    rendered = (logits + alive.log()[..., None, None]).softmax(1)
    assert slots_owning_pixels(rendered, 8).tolist() == [[True, False, False, False]]
    assert slots_owning_pixels(rendered, 8, alive).tolist() == [[True, True, False, False]]


def test_needed_slots_drop_a_duplicate_painter_but_keep_every_object():
    """Two slots paint the same white table, each the argmax at ~half its pixels: slots_owning_pixels keeps both,
    slots_needed keeps one of them, the 9 px blue agent, the 4 px patch only when min_pixels allows it, and
    a slot whose colour matches what would paint its pixels anyway (a white patch on the white table)."""
    logits = torch.zeros(1, 5, 96, 96)
    logits[0, 0] = 3.0
    logits[0, 1] = 3.0 + 0.01 * torch.randn(96, 96)  # the duplicate: splits the table's argmax with slot 0
    logits[0, 2, 10:13, 10:13] = 9.0  # the agent
    logits[0, 3, 50:52, 50:52] = 9.0  # a 4 px object
    logits[0, 4, 70:80, 70:80] = 9.0  # a 100 px patch the colour of the table
    rgb = torch.ones(1, 5, 3, 96, 96)
    rgb[0, 2] = torch.tensor([0.25, 0.4, 0.9])[:, None, None]
    rgb[0, 3] = torch.tensor([0.5, 0.5, 0.6])[:, None, None]
    masks = logits.softmax(1)
    alive = torch.ones(1, 5)
    assert slots_owning_pixels(masks, 8).tolist() == [[True, True, True, False, True]]
    need = slots_needed(masks, rgb, alive, 8, 0.1)[0].tolist()
    assert need[0] != need[1] and need[2:] == [True, False, False]
    assert slots_needed(masks, rgb, alive, 4, 0.1)[0].tolist()[2:] == [True, True, False]
    # judged as if alive: the agent fading (p_alive 1e-3) is still needed, as are its painted pixels' owners
    fading = torch.tensor([[1.0, 1.0, 1e-3, 1.0, 1.0]])
    rendered = (logits + fading.log()[..., None, None]).softmax(1)
    assert slots_needed(rendered, rgb, fading, 8, 0.1)[0].tolist()[2] is True
    # a lone slot is never dropped, whatever it paints
    assert slots_needed(masks[:, :1] * 0 + 1, rgb[:, :1], alive[:, :1], 8, 0.1).tolist() == [[True]]


def test_mask_colour_spread_is_zero_for_one_colour_slots_and_counts_a_slot_painting_beside_its_object():
    """A blue agent slot on a white table: 0 while each slot paints one colour; when the agent's mask also covers
    100 table pixels that it paints white there, the spread is their share of the frame times their squared
    distance from the slot's mean colour, and it falls as the mask retreats to the agent."""
    masks = torch.zeros(1, 2, 96, 96)
    masks[0, 0] = 1.0
    masks[0, :, 10:19, 10:19] = torch.tensor([0.0, 1.0])[:, None, None]  # 81 agent pixels
    rgb = torch.ones(1, 2, 3, 96, 96)
    rgb[0, 1] = torch.tensor([0.2, 0.3, 0.9])[:, None, None]
    assert mask_colour_spread(masks, rgb).item() == pytest.approx(0.0, abs=1e-9)
    halo = torch.zeros(96, 96, dtype=torch.bool)
    halo[30:40, 30:40] = True  # 100 table pixels the agent slot claims, painted white as the data has them
    fat_masks, fat_rgb = masks.clone(), rgb.clone()
    fat_masks[0, 0][halo], fat_masks[0, 1][halo] = 0.0, 1.0
    fat_rgb[0, 1][:, halo] = 1.0
    blue, white = torch.tensor([0.2, 0.3, 0.9]), torch.ones(3)
    mean = (81 * blue + 100 * white) / 181
    expect = (81 * ((blue - mean) ** 2).sum() + 100 * ((white - mean) ** 2).sum()) / 96 ** 2
    assert mask_colour_spread(fat_masks, fat_rgb).item() == pytest.approx(expect.item(), rel=1e-5)
    half = fat_masks.clone()
    half[0, :, 30:35, 30:40] = torch.tensor([1.0, 0.0])[:, None, None]
    assert 0 < mask_colour_spread(half, fat_rgb).item() < expect.item()


def test_augmented_lagrangian_multiplier_is_updated():
    m = _model()
    c = m.dynamics.causal
    a0, r0 = float(c.alpha), float(c.rho)
    c.update_multiplier(0.5)
    assert float(c.alpha) == pytest.approx(a0 + r0 * 0.5) and float(c.rho) > r0


def test_imagine_equals_repeated_step_and_sequence_mode():
    m, b = _model(), _batch(T=4)
    with torch.no_grad():
        st = m.observe(b["frames"], b["actions"][:, :3])
        acts = torch.rand(2, 6, 2) * 2 - 1
        traj = m.imagine(st, acts)
        s = st
        for h in range(6):
            s = m.step(s, acts[:, h])
            assert torch.equal(traj.slots[:, h], s.slots)
        # recurrent step mode == parallel sequence mode on the same inputs
        T = CFG.history  # the whole history window: covers the step mode's cached/windowed context
        z = torch.randn(2, T, CFG.n_slots, CFG.d_slot)
        alive = torch.rand(2, T, CFG.n_slots)
        a = torch.rand(2, T, 2)
        seq = m.dynamics.sequence(z, alive, a)
        dyn = m.dynamics.initial_state(2, "cpu")
        for t in range(T):
            pred, dyn, ev, _ = m.dynamics.step(z[:, t], alive[:, t], a[:, t], dyn)
            assert torch.allclose(pred, seq["pred"][:, t], atol=1e-5)
            assert torch.allclose(ev, seq["events"][:, t], atol=1e-5)


def test_candidate_expansion_of_a_state():
    m, b = _model(), _batch(T=3)
    st = m.observe(b["frames"], b["actions"][:, :2])
    rep = st.index(torch.tensor([1, 1, 0]))
    assert torch.equal(rep.slots[0], st.slots[1]) and torch.equal(rep.slots[2], st.slots[0])
    with torch.no_grad():
        a = torch.rand(1, 2)
        assert torch.allclose(m.step(rep, a.expand(3, 2)).slots[0], m.step(st, a.expand(2, 2)).slots[1], atol=1e-6)


@pytest.mark.parametrize("seed", range(10))
def test_losses_are_finite_at_initialisation(seed):
    torch.manual_seed(seed)
    m = HCLSM(CFG).train()
    out = compute_losses(m, HCLSM(CFG), _batch(seed=seed), stage=2)
    for k, v in out.items():
        assert torch.isfinite(v).all(), (seed, k)
    out["total"].backward()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)


@pytest.mark.parametrize("target", ["unbiased", "masks", "needed"])
def test_existence_targets_train_and_bad_targets_are_named(target):
    torch.manual_seed(0)
    cfg = CFG.replace(existence_target=target)
    m = HCLSM(cfg).train()
    out = compute_losses(m, HCLSM(cfg), _batch(), stage=1)
    assert torch.isfinite(out["existence"]) and torch.isfinite(out["total"])
    with pytest.raises(ValueError, match="existence_target must be"):
        bad = CFG.replace(existence_target="soft")
        compute_losses(HCLSM(bad), HCLSM(bad), _batch(), stage=1)


def test_raw_jepa_space_counts_scale_and_trains_finite():
    """jepa_space="raw": a prediction at twice the target's scale costs exactly 1 (layer_norm: 0, blind to it);
    the stage-2 losses with it and the open-loop term are finite, with finite gradients."""
    from hclsm.world_model.losses import slot_prediction_error

    t = torch.randn(2, 3, 4, 8)
    assert torch.allclose(slot_prediction_error(2 * t, t, "raw"), torch.ones(2, 3))
    assert slot_prediction_error(2 * t, t, "layer_norm").abs().max() < 1e-4
    torch.manual_seed(0)
    cfg = CFG.replace(jepa_space="raw", w_rollout_jepa=1.0)
    m = HCLSM(cfg).train()
    out = compute_losses(m, HCLSM(cfg), _batch(), stage=2)
    assert torch.isfinite(out["jepa"]) and torch.isfinite(out["rollout_jepa"]) and out["rollout_jepa"] > 0
    out["total"].backward()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)
    with pytest.raises(ValueError, match="jepa_space"):
        CFG.replace(jepa_space="cosine")


def test_posterior_jepa_target_is_the_detached_posterior():
    """jepa_target="posterior": the one-step prediction error is measured against the online posterior of the
    next frame (0 when the dynamics predicts it exactly), and never with slots that the loss could move."""
    from hclsm.world_model import losses

    torch.manual_seed(0)
    cfg = CFG.replace(jepa_target="posterior", jepa_space="raw")
    m, b = HCLSM(cfg).train(), _batch()
    seen = {}
    real = losses.slot_prediction_error

    def spy(pred, tgt, space):
        seen.setdefault("tgt", tgt)  # the first call is the one-step term; the open-loop one follows
        return real(pred, tgt, space)

    losses.slot_prediction_error = spy
    try:
        losses.compute_losses(m, None, b, stage=2)  # no EMA target model needed
    finally:
        losses.slot_prediction_error = real
    with torch.no_grad():
        post = m.encode_sequence(m._frames(b["frames"]), b["actions"][:, :-1].float(), need_state=False)["slots"]
    assert not seen["tgt"].requires_grad
    assert torch.allclose(seen["tgt"].sort(-2).values, post[:, 1:].sort(-2).values, atol=1e-5)
    with pytest.raises(ValueError, match="dyn_grad_to_slots=False"):
        CFG.replace(jepa_target="posterior", dyn_grad_to_slots=True)


@pytest.mark.parametrize("grad_to_slots", [True, False])
def test_prediction_terms_reach_perception_only_when_allowed(grad_to_slots):
    """dyn_grad_to_slots=False: the stage-2 terms train the dynamics, never the slots."""
    torch.manual_seed(0)
    # with gradients to the slots the target must be the EMA encoder's (the posterior one is refused)
    cfg = CFG.replace(dyn_grad_to_slots=grad_to_slots, jepa_target="ema" if grad_to_slots else "posterior")
    m = HCLSM(cfg).train()
    out = compute_losses(m, HCLSM(cfg), _batch(), stage=2)
    # the slots' makers; the existence head is not one (it also reads predicted slots, by design)
    percep = list(m.perception.parameters()) + [p for n, p in m.slot_attention.named_parameters()
                                                if not n.startswith("exist.")]
    dyn = [p for p in m.dynamics.parameters() if p.requires_grad]
    for term in ("jepa", "pred_recon", "reward"):
        g_percep = torch.autograd.grad(out[term], percep, retain_graph=True, allow_unused=True)
        g_dyn = torch.autograd.grad(out[term], dyn, retain_graph=True, allow_unused=True)
        reached = any(g is not None and g.abs().sum() > 0 for g in g_percep)
        assert reached == grad_to_slots, term
        assert any(g is not None and g.abs().sum() > 0 for g in g_dyn), term  # the dynamics still learn


def test_bad_inputs_give_clear_errors():
    m, b = _model(), _batch(T=3)
    with pytest.raises(ValueError, match="channels last"):
        m.observe(b["frames"].permute(0, 1, 3, 4, 2), b["actions"])
    with pytest.raises(ValueError, match=r"\(B, T, 3, 96, 96\)"):
        m.observe(b["frames"][..., :64, :64], b["actions"])
    bad = b["actions"].clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        m.observe(b["frames"], bad)
    st = m.observe(b["frames"], b["actions"])
    with pytest.raises(ValueError, match="NaN"):
        m.step(st, torch.full((2, 2), float("inf")))
    with pytest.raises(ValueError, match="expected 2"):
        m.observe(b["frames"], b["actions"][:, :1])


def _fit_static_frame(cfg, steps=300, lr=2e-3):
    """MSE after fitting the tiny decoder (one slot, zero latent) to one PushT-like frame: ~97% pure
    white, a green bar and a grey bar. Returns (final MSE, MSE of an all-white image)."""
    from hclsm.world_model.decoder import BroadcastDecoder

    torch.manual_seed(0)
    frame = torch.ones(1, 3, 96, 96)
    frame[:, :, 40:46, 20:60] = torch.tensor([0.55, 0.93, 0.55])[:, None, None]
    frame[:, :, 60:80, 50:56] = torch.tensor([0.47, 0.53, 0.6])[:, None, None]
    dec = BroadcastDecoder(cfg.replace(n_slots=1))
    opt = torch.optim.Adam(dec.parameters(), lr=lr)
    z, alive = torch.zeros(1, 1, cfg.d_slot), torch.ones(1, 1)
    for _ in range(steps):
        loss = ((dec(z, alive)[0] - frame) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float(((dec(z, alive)[0] - frame) ** 2).mean()), float(((1 - frame) ** 2).mean())


def test_decoder_learns_a_mostly_white_frame_where_the_sigmoid_decoder_stalls():
    # A sigmoid reaches white only at an infinite logit; the old decoder drove its shared bias up until
    # it was saturated on the objects too and stalled at the all-white error. Linear colours, the
    # position map and GroupNorm fit the frame.
    err, white = _fit_static_frame(CFG)
    assert err < 0.25 * white, (err, white)
    old, _ = _fit_static_frame(CFG.replace(dec_rgb="sigmoid", dec_pos_map=False, dec_norm=False))
    assert old > 0.6 * white, (old, white)


def test_configs_from_before_a_field_existed_load_with_what_they_were_trained_with():
    """A checkpoint's config saved before a training option existed gets the value it trained with, not
    today's default (the 2026-12-14 shipped model: tracking from the prediction, EMA layer-norm target)."""
    newer = ("existence_target", "track_init", "dyn_grad_to_slots", "jepa_space", "jepa_target")
    old = HCLSMConfig.from_dict({k: v for k, v in CFG.replace(w_rollout_jepa=0.0).to_dict().items()
                                 if k not in newer})
    assert (old.existence_target, old.track_init, old.dyn_grad_to_slots) == ("masks", "prediction", True)
    assert (old.jepa_space, old.jepa_target) == ("layer_norm", "ema")
    assert HCLSMConfig.from_dict(CFG.to_dict()) == CFG  # a config saved today comes back unchanged


def test_checkpoints_from_before_the_decoder_split_load_and_decode_the_same():
    from hclsm.world_model.decoder import BroadcastDecoder

    torch.manual_seed(0)
    old_cfg = HCLSMConfig.from_dict({k: v for k, v in CFG.to_dict().items()
                                     if k not in ("dec_rgb", "dec_pos_map", "dec_norm")})
    assert (old_cfg.dec_rgb, old_cfg.dec_pos_map, old_cfg.dec_norm) == ("sigmoid", False, False)
    dec = BroadcastDecoder(old_cfg).eval()
    sd = dec.state_dict()
    w_slot, b, w_coord = sd.pop("slot_in.weight"), sd.pop("slot_in.bias"), sd.pop("coord_in.weight")
    sd["inp.weight"] = torch.cat([w_slot[:, :, None, None], w_coord], 1)  # the old 1x1 conv over [slot; coords]
    sd["inp.bias"] = b
    again = BroadcastDecoder(old_cfg).eval()
    again.load_state_dict(sd)
    z, alive = torch.randn(2, CFG.n_slots, CFG.d_slot), torch.rand(2, CFG.n_slots)
    assert torch.allclose(dec(z, alive)[0], again(z, alive)[0], atol=1e-6)


def test_slot_frame_features_are_the_cells_coordinates_in_the_slots_frame():
    from hclsm.world_model.decoder import FRAME_FREQS, slot_frame_features

    lin = torch.linspace(-1, 1, 5)
    ys, xs = torch.meshgrid(lin, lin, indexing="ij")
    # a frame at (0.5, 0) (tanh'd), heading along +y (unnormalised on purpose): u = dy, v = -dx
    f = slot_frame_features(torch.tensor([[math.atanh(0.5), 0.0, 0.0, 3.0]]), 5)
    assert f.shape == (1, 2 + 4 * len(FRAME_FREQS), 5, 5)
    assert torch.allclose(f[0, 0], ys, atol=1e-6) and torch.allclose(f[0, 1], -(xs - 0.5), atol=1e-6)
    assert torch.allclose(f[0, 2], torch.sin(FRAME_FREQS[0] * math.pi * ys), atol=1e-5)  # first sine: u's
    assert f[0, :2, 2, 3].abs().max() < 1e-6  # the frame's own cell (row 2, column 3) is its origin


# 48: no upsampling stage, only the broadcast and the output; frame_mlp 8: the per-pixel MLP too
@pytest.mark.parametrize("dec_grid, frame_mlp", [(12, 0), (48, 0), (12, 8)])
def test_a_decoder_given_slot_frames_starts_as_the_one_it_was_loaded_from_then_reads_the_frames(dec_grid, frame_mlp):
    from hclsm.world_model.decoder import BroadcastDecoder

    torch.manual_seed(0)
    plain = BroadcastDecoder(CFG.replace(dec_grid=dec_grid)).eval()
    framed = BroadcastDecoder(CFG.replace(dec_grid=dec_grid, dec_slot_frames=True, dec_frame_mlp=frame_mlp)).eval()
    missing, unexpected = framed.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith(("frame.", "frame_in.", "frame_mlp")) for k in missing)
    assert any(k.startswith("frame_mlp") for k in missing) == bool(frame_mlp)
    z, alive = torch.randn(2, CFG.n_slots, CFG.d_slot), torch.rand(2, CFG.n_slots)
    with torch.no_grad():
        for a, b in zip(plain(z, alive), framed(z, alive), strict=True):
            assert torch.equal(a, b)
        # once the frame layers are not zero, the slots' frames change the image
        for conv in framed.frame_mlp[-1:] if frame_mlp else framed.frame_in:
            conv.weight.normal_()
        turned = framed(z, alive)[0]
        head = framed.frame[-1] if frame_mlp else framed.frame  # with the frame MLP the frame is read by an MLP
        head.bias[2:4] = head.bias[2:4].flip(0)  # every slot's heading turned
        assert not torch.allclose(turned, plain(z, alive)[0], atol=1e-3)
        assert not torch.allclose(turned, framed(z, alive)[0], atol=1e-3)


def test_a_frame_mlp_draws_a_thin_tee_that_the_frames_linear_features_cannot():
    """Why dec_frame_mlp: a 1x1 convolution of slot_frame_features is a sum of sines and cosines of u and of v at
    FRAME_FREQS (periods of a quarter of the image or more), too smooth for the block's arms (an eighth of the image
    wide at 96 x 96: 5.6 px). Fit both to a T with arms 0.12 wide in frames of random position and heading."""
    from hclsm.world_model.decoder import FRAME_FREQS, slot_frame_features

    torch.manual_seed(0)
    n_feat = 2 + 4 * len(FRAME_FREQS)
    feats = slot_frame_features(torch.cat([torch.rand(96, 2) - 0.5, torch.randn(96, 2)], 1), 32)
    u, v = feats[:, 0], feats[:, 1]
    bar, stem = (u.abs() < 0.4) & ((v - 0.1).abs() < 0.06), (u.abs() < 0.06) & (v > -0.3) & (v < 0.1)
    target = (bar | stem).float()

    def iou_after_fit(net) -> float:
        opt = torch.optim.Adam(net.parameters(), 1e-2)
        for _ in range(300):
            loss = torch.nn.functional.binary_cross_entropy_with_logits(net(feats[:64])[:, 0], target[:64])
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            pred, true = net(feats[64:])[:, 0] > 0, target[64:] > 0
        return float((pred & true).sum() / (pred | true).sum())

    linear = iou_after_fit(torch.nn.Conv2d(n_feat, 1, 1))
    mlp = iou_after_fit(torch.nn.Sequential(torch.nn.Conv2d(n_feat, 32, 1), torch.nn.GELU(), torch.nn.Conv2d(32, 32, 1),
                                            torch.nn.GELU(), torch.nn.Conv2d(32, 1, 1)))
    assert linear < 0.3 and mlp > 0.85, (linear, mlp)


def test_a_frame_mlp_without_slot_frames_is_refused():
    with pytest.raises(ValueError, match="dec_frame_mlp=8.*dec_slot_frames=True"):
        CFG.replace(dec_frame_mlp=8)
    with pytest.raises(ValueError, match="dec_frame_mlp=-1"):
        CFG.replace(dec_slot_frames=True, dec_frame_mlp=-1)


@pytest.mark.parametrize("event_layers", [1, 2])
def test_left_padded_history_with_a_valid_mask_steps_like_the_unpadded_one(event_layers):
    # what the vector dream env relies on after one env's autoreset: rows of different history
    # lengths share one tensor, the shorter ones left-padded with junk that hist_valid masks out
    from hclsm.world_model.dynamics.hierarchy import DynState
    from hclsm.world_model.model import LatentState

    m = _model(event_layers=event_layers)
    B, pad = 2, 5
    frames, actions = torch.rand(B, 4, 3, 96, 96), torch.rand(B, 3, 2) * 2 - 1
    with torch.no_grad():
        s = m.observe(frames, actions)
        d = s.dyn
        L = d.hist.shape[1]
        padded = LatentState(s.slots, s.alive, DynState(
            d.h_obj, d.h_glob, torch.cat([torch.randn(B, pad, d.hist.shape[2]) * 3, d.hist], 1),
            torch.cat([torch.randn(B, pad) * 3, d.hist_ev], 1),
            torch.cat([torch.zeros(B, pad, dtype=torch.bool), torch.ones(B, L, dtype=torch.bool)], 1)))
        plan = torch.rand(B, 10, 2) * 2 - 1  # long enough for the padding to slide out of the history window
        a, b = m.imagine(s, plan), m.imagine(padded, plan)
    assert torch.allclose(a.slots, b.slots, atol=1e-5)
    assert torch.allclose(a.alive, b.alive, atol=1e-6)


def test_shipped_checkpoint_is_what_its_model_card_says():
    """checkpoints/hclsm_default.pt: small preset, fixed decoder, unbiased existence target, <= 15 MB,
    trained with the 2026-12-15 defaults (tracking from the previous frame, no prediction gradient into
    the slots, raw-space one-step and open-loop prediction against the detached posterior)."""
    from pathlib import Path

    import hclsm

    path = Path(__file__).resolve().parents[1] / "checkpoints" / "hclsm_default.pt"
    assert path.stat().st_size <= 15_000_000
    # readable without a GPU by a plain torch.load (the session-35 file held CUDA tensors); its existence head,
    # heads and dynamics refit in session 47 (fit_existence, fit_heads, fit_dynamics, in that order), its dynamics
    # refit again in session 50 from that file (each refit record keeps the one it replaced as "previous")
    ck = torch.load(path, weights_only=False)
    assert all(t.device.type == "cpu" for t in ck["model"].values())
    assert ck["existence_fit"]["target"] == "slots_needed"
    assert ck["head_fit"]["from"] == "runs/existence.pt"
    assert ck["dynamics_fit"]["previous"]["from"] == "runs/existence_heads.pt" and ck["dynamics_fit"]["steps"] == 406
    # its decoder (only) refit in session 49 with slot frames and the per-pixel frame MLP, the pose taught, and fit on
    # for 2,000 steps at lr 3e-4 in session 50
    fit = ck["decoder_fit"]
    assert (fit["frame_mlp"], fit["frame_pose_weight"], fit["frame_pose_slots"]) == (64, 1.0, "all")
    assert (fit["steps"], fit["lr"], fit["w_colour"], fit["previous"]["steps"]) == (2000, 3e-4, 0.0, 3000)
    m = hclsm.load_pretrained()
    cfg = m.cfg
    assert (cfg.preset_name, cfg.dec_rgb, cfg.dec_pos_map, cfg.existence_target) == ("small", "linear", True,
                                                                                      "unbiased")
    assert (cfg.track_init, cfg.dyn_grad_to_slots) == ("previous", False)
    assert cfg.dec_slot_frames and cfg.dec_frame_mlp == 64
    assert (cfg.jepa_space, cfg.jepa_target, cfg.w_rollout_jepa) == ("raw", "posterior", 1.0)
    frames = torch.full((1, 1, 3, 96, 96), 255, dtype=torch.uint8)
    state = m.observe(frames)
    assert state.slots.shape == (1, cfg.n_slots, cfg.d_slot) and torch.isfinite(state.slots).all()
