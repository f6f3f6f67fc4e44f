"""The assembled model: composite loss, frozen parts, sampling, and the paper preset's shapes."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from lerobot_gstvla.dacot.schema import DACOT_DIM, render_text
from lerobot_gstvla.model.encoders import FrozenFeatureCache
from lerobot_gstvla.model.geometry import shift_views
from lerobot_gstvla.model.gstvla import LOSS_KEYS, GSTVLAModel, ModelInputs
from lerobot_gstvla.model.presets import paper_model_config, tiny_model_config
from lerobot_gstvla.model.text import encode_cot, encode_instructions

S, A, T, B = 6, 4, 10, 2


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return GSTVLAModel(tiny_model_config(state_dim=S, action_dim=A))


def batch(model, seed=0):
    g = torch.Generator().manual_seed(seed)
    size = model.cfg.encoder.image_size
    ii, im = encode_instructions(model.tokenizer, ["pick up the red cube", "push the block"], 48)
    rng = np.random.default_rng(seed)
    texts = [render_text(rng.normal(0, 0.1, DACOT_DIM).astype(np.float32)) for _ in range(B)]
    ci, cm = encode_cot(model.tokenizer, texts, model.cfg.reasoning.max_cot_tokens)
    K = torch.tensor([[160.0, 0, size / 2], [0, 160.0, size / 2], [0, 0, 1]]).expand(B, 3, 3)
    return ModelInputs(
        images=torch.rand(B, 3, size, size, generator=g),
        intrinsics=K,
        state=torch.randn(B, S, generator=g),
        instruction_ids=ii,
        instruction_mask=im,
        depth=0.5 + torch.rand(B, 1, size, size, generator=g),
        cot_ids=ci,
        cot_mask=cm,
        actions=torch.randn(B, T, A, generator=g),
        action_is_pad=torch.zeros(B, T, dtype=torch.bool),
    )


def test_loss_is_the_weighted_sum_of_its_terms(model):
    torch.manual_seed(1)
    loss, terms = model(batch(model))
    assert set(terms) == set(LOSS_KEYS)
    w = model.cfg.loss
    lb = model.cfg.expert.load_balance_weight * terms["load_balance"]
    expected = (
        w.flow_weight * terms["flow_loss"]
        + w.cot_weight * terms["cot_loss"]
        + w.depth_weight * terms["depth_loss"]
        + lb
    )
    assert torch.allclose(loss, expected, atol=1e-5)
    assert all(terms[k] > 0 for k in ("flow_loss", "cot_loss", "depth_loss"))


@pytest.mark.parametrize("term,weight_field", [("cot_loss", "cot_weight"), ("depth_loss", "depth_weight")])
def test_each_loss_term_can_be_switched_off(model, term, weight_field):
    x = batch(model)
    torch.manual_seed(2)
    full, terms = model(x)
    old = model.cfg.loss
    model.cfg.loss = replace(old, **{weight_field: 0.0})
    try:
        torch.manual_seed(2)
        off, terms_off = model(x)
    finally:
        model.cfg.loss = old
    assert terms_off[term] == 0
    if term == "depth_loss":  # the rest of the graph is unchanged: total drops by exactly the weighted term
        assert torch.allclose(off, full - old.depth_weight * terms["depth_loss"], atol=1e-5)
    else:  # without CoT tokens the sequence (and so the flow loss) changes; the CoT term is gone
        assert torch.allclose(
            off,
            terms_off["flow_loss"]
            + old.depth_weight * terms_off["depth_loss"]
            + model.cfg.expert.load_balance_weight * terms_off["load_balance"],
            atol=1e-5,
        )


def test_frozen_encoders_get_no_gradient_and_stay_in_eval(model):
    model.train()
    assert not model.semantic_encoder.training
    model.zero_grad()
    loss, _ = model(batch(model))
    loss.backward()
    assert all(p.grad is None and not p.requires_grad for p in model.semantic_encoder.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.gst.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.expert.parameters())


def test_sampling_returns_a_chunk_and_a_parsable_cot(model):
    model.eval()
    x = batch(model)
    timings = {}
    out = model.sample_actions(x, noise=torch.zeros(B, T, A), timings=timings)
    assert out.actions.shape == (B, T, A) and torch.isfinite(out.actions).all()
    assert len(out.reasoning.cot_text) == B
    assert set(timings) == {"encode", "gst", "cot", "ode"}
    again = model.sample_actions(x, noise=torch.zeros(B, T, A))
    assert torch.equal(out.actions, again.actions)  # deterministic for a fixed noise


def test_missing_depth_without_a_depth_expert_is_a_clear_error(model):
    x = batch(model)
    x.depth = None
    with pytest.raises(ValueError, match="_depth"):
        model(x)


def test_paper_preset_builds_from_configs_with_the_documented_widths():
    with torch.device("meta"):  # shapes and counts without allocating ~1.1 B parameters
        m = GSTVLAModel(paper_model_config(random_init=True))
    enc = m.semantic_encoder
    assert (enc.feature_dim, enc.patch_size, enc.grid_size(224, 224)) == (1152, 14, (16, 16))
    assert m.gst.param_head[0].in_features == 1152 and [
        layer.out_features for layer in m.gst.param_head if hasattr(layer, "out_features")
    ] == [768, 512, 7]
    assert m.gst.opacity_head[0].in_features == 3 * 1152
    assert m.gst.token_proj.in_features == 1152 + 36 + 3 + 1 and m.gst.token_proj.out_features == 768
    assert m.gst.pool.queries.shape == (128, 768)
    assert m.reasoning.hidden_size == 896 and len(m.reasoning.decoder.layers) == 24
    assert m.expert.cfg.width == 512 and len(m.expert.layers) == 6

    def count(mod):
        return sum(p.numel() for p in mod.parameters())

    assert 400e6 < count(m.semantic_encoder) < 430e6  # SigLIP So400m vision tower
    assert 5e6 < count(m.gst) < 7e6


def test_state_dropout_hides_the_state_in_training_only(model):
    """loss.state_dropout=1 trains as if every state were zero (the normalised mean); 0 and eval mode use
    the state as given."""
    x, zeroed = batch(model), batch(model)
    zeroed.state = torch.zeros_like(x.state)
    old = model.cfg.loss

    def loss_of(inputs, p):
        model.cfg.loss = replace(old, state_dropout=p)
        try:
            torch.manual_seed(3)
            return model(inputs)[1]["flow_loss"]
        finally:
            model.cfg.loss = old

    model.train()
    assert torch.equal(loss_of(x, 1.0), loss_of(zeroed, 1.0))  # every state dropped: the two batches agree
    assert not torch.allclose(loss_of(x, 0.0), loss_of(zeroed, 0.0))  # without dropout the state matters
    model.cfg.loss = replace(old, state_dropout=1.0)
    try:
        assert torch.count_nonzero(model.drop_state(x.state)) == 0
        model.eval()
        assert torch.equal(model.drop_state(x.state), x.state)  # never at inference
    finally:
        model.cfg.loss = old
        model.train()
    with pytest.raises(ValueError, match="state_dropout"):
        replace(old, state_dropout=1.5)


def test_random_shift_moves_the_views_in_training_only(model):
    """loss.random_shift=4: each training frame is geometry.shift_views of its inputs by a shift within
    +-4 px (read back from K's principal point), the feature cache is bypassed, and the loss is still a
    finite sum of its terms; eval mode sees the inputs as given."""
    x = batch(model)
    x.frame_ids = torch.arange(B)
    old, old_cache = model.cfg.loss, model.feature_cache
    model.cfg.loss = replace(old, random_shift=4)
    model.feature_cache = FrozenFeatureCache(1 << 26)
    try:
        model.train()
        torch.manual_seed(5)
        images, depth, K, ids = model.augment_views(x.images, x.depth, x.intrinsics, x.frame_ids)
        shifts = (K[:, :2, 2] - x.intrinsics[:, :2, 2]).round().long()
        assert ids is None and (shifts.abs() <= 4).all() and shifts.abs().sum() > 0
        ref_images, ref_depth, _ = shift_views(x.images, x.depth, x.intrinsics, shifts)
        assert torch.equal(images, ref_images) and torch.equal(depth, ref_depth)
        loss, terms = model(x)
        assert torch.isfinite(loss) and terms["depth_loss"] > 0
        assert model.feature_cache.hits + model.feature_cache.misses == 0  # shifted frames are not cached
        x.depth = None  # the depth expert's case: refused, its depth of the shifted-in border is not measured
        with pytest.raises(ValueError, match="random_shift"):
            model.augment_views(x.images, None, x.intrinsics, x.frame_ids)
        model.eval()
        assert model.augment_views(x.images, x.depth, x.intrinsics, x.frame_ids)[0] is x.images
    finally:
        model.cfg.loss, model.feature_cache = old, old_cache
        model.train()
    with pytest.raises(ValueError, match="random_shift"):
        replace(old, random_shift=-1)


def test_compiled_losses_equal_the_eager_ones():
    """loss.compile (GSTVLAModel.losses through torch.compile, with the fused renderer and the dense MoE
    dispatch of the fast path): the same loss terms and gradients as eager on the same draws."""
    cfg = tiny_model_config(state_dim=S, action_dim=A)
    cfg.render = replace(cfg.render, fused=True)
    # one block of the language model and of the expert: the graph of every op the tiny preset compiles,
    # at half the tracing and code generation of two blocks each
    cfg.expert = replace(cfg.expert, moe_dispatch="dense", num_layers=1)
    cfg.reasoning = replace(cfg.reasoning, lm_config={**cfg.reasoning.lm_config, "num_hidden_layers": 1})
    torch.manual_seed(0)
    m = GSTVLAModel(cfg).train()
    x = batch(m)

    def step(compiled: bool):
        m.cfg.loss = replace(cfg.loss, compile=compiled)
        m.zero_grad(set_to_none=True)
        torch.manual_seed(7)
        loss, terms = m(x)
        loss.backward()
        return terms, {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}

    eager, compiled = step(False), step(True)
    for k in LOSS_KEYS:
        assert torch.allclose(eager[0][k], compiled[0][k], rtol=1e-4, atol=1e-6), k
    assert eager[1].keys() == compiled[1].keys()
    for name, g in eager[1].items():
        assert torch.allclose(g, compiled[1][name], rtol=1e-3, atol=1e-6), name
