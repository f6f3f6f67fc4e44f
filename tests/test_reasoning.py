import copy
from dataclasses import replace

import pytest
import torch
from transformers import AutoModelForCausalLM

from lerobot_gstvla.model.config import ReasoningConfig
from lerobot_gstvla.model.decoding import LEAN_FAMILIES
from lerobot_gstvla.model.reasoning import ReasoningCore, ReasoningInputs, build_language_model
from lerobot_gstvla.model.text import encode_cot, encode_instructions

D_G, C, S, N_G, N_P = 24, 20, 5, 6, 10
FAMILY = {
    "qwen2": {"model_type": "qwen2"},
    "llama": {"model_type": "llama"},
    "gemma": {"model_type": "gemma", "head_dim": 8},
}


def _cfg(family: str = "qwen2", **kw) -> ReasoningConfig:
    lm = {
        **FAMILY[family],
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "vocab_size": 300,
        "max_position_embeddings": 256,
    }
    base = {
        "lm_name": None,
        "lm_config": lm,
        "tokenizer": "byte",
        "projector_heads": 4,
        "cot_cross_attn_heads": 4,
        "lora_r": 4,
        "lora_alpha": 8,
        "num_action_queries": 3,
        "max_cot_tokens": 24,
    }
    if family not in LEAN_FAMILIES:  # Gemma scales embeddings and norms its own way: its own forward
        base["decode"] = "transformers"
    return ReasoningConfig(**{**base, **kw})


def _core(cfg=None, seed=0, active=False) -> ReasoningCore:
    torch.manual_seed(seed)
    core = ReasoningCore(cfg or _cfg(), token_dim=D_G, semantic_dim=C, state_dim=S).eval()
    if active:  # trained-looking state: open gates and non-zero LoRA B, so every path matters
        with torch.no_grad():
            for name, p in core.named_parameters():
                if name.endswith(".gate"):
                    p.fill_(0.7)
                elif "lora_B" in name:
                    p.normal_(0.0, 0.2)
    return core


def _inputs(core, instructions=("pick up the cube", "open it"), cots=("c1: (0.10, 0.20)", "x"), seed=1):
    g = torch.Generator().manual_seed(seed)
    b = len(instructions)
    raw_mask = torch.ones(b, N_P, dtype=torch.bool)
    raw_mask[-1, -3:] = False  # some invalid patches
    ii, im = encode_instructions(core.tokenizer, list(instructions), 48)
    ci, cm = encode_cot(core.tokenizer, list(cots), 64)
    inputs = ReasoningInputs(
        pooled=torch.randn(b, N_G, D_G, generator=g),
        semantic=torch.randn(b, N_P, C, generator=g),
        raw_tokens=torch.randn(b, N_P, D_G, generator=g),
        raw_mask=raw_mask,
        instruction_ids=ii,
        instruction_mask=im,
        state=torch.randn(b, S, generator=g),
    )
    return inputs, ci, cm


def _row(inputs: ReasoningInputs, i: int) -> ReasoningInputs:
    """Sample i alone, its instruction padding stripped."""
    n = int(inputs.instruction_mask[i].sum())
    return ReasoningInputs(
        pooled=inputs.pooled[i : i + 1],
        semantic=inputs.semantic[i : i + 1],
        raw_tokens=inputs.raw_tokens[i : i + 1],
        raw_mask=inputs.raw_mask[i : i + 1],
        instruction_ids=inputs.instruction_ids[i : i + 1, :n],
        instruction_mask=inputs.instruction_mask[i : i + 1, :n],
        state=inputs.state[i : i + 1],
    )


@pytest.mark.parametrize("family", ["qwen2", "llama", "gemma"])
def test_zero_gate_reproduces_plain_lm_logits(family):
    cfg = _cfg(family)
    torch.manual_seed(0)
    plain = build_language_model(cfg).eval()
    core = _core(cfg, seed=0)
    inputs, _, _ = _inputs(core)
    embeds = torch.randn(2, 9, core.hidden_size)
    mask = torch.ones(2, 9, dtype=torch.bool)
    mask[1, 4:6] = False  # padding in the middle, as in the assembled sequence
    pos = (mask.long().cumsum(1) - 1).clamp(min=0)
    with torch.no_grad():
        want = plain(inputs_embeds=embeds, attention_mask=mask.long(), position_ids=pos).logits
        ctx = core._context(inputs.raw_tokens, inputs.raw_mask)
        got = core.logits(core._run(embeds, mask, ctx))
        assert torch.equal(got, want)
        for name, p in core.named_parameters():
            if name.endswith(".gate"):
                p.fill_(0.5)
        assert (core.logits(core._run(embeds, mask, ctx)) - want).abs().max() > 1e-3  # the sublayer is wired


def test_lm_loaded_by_name_from_a_saved_folder(tmp_path):
    cfg = _cfg()
    torch.manual_seed(3)
    saved = build_language_model(cfg).eval()
    saved.save_pretrained(tmp_path)
    core = _core(_cfg(lm_config=None, lm_name=str(tmp_path)), seed=99)
    assert type(core.lm) is type(AutoModelForCausalLM.from_pretrained(tmp_path))
    embeds = torch.randn(1, 5, 32)
    mask = torch.ones(1, 5, dtype=torch.bool)
    inputs, _, _ = _inputs(core, instructions=("a",), cots=("b",))
    with torch.no_grad():
        want = saved(inputs_embeds=embeds).logits
        got = core.logits(core._run(embeds, mask, core._context(inputs.raw_tokens, inputs.raw_mask)))
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    assert all(p.item() == 0.0 for n, p in core.named_parameters() if n.endswith(".gate"))


def test_kv_cached_generation_equals_uncached_token_for_token():
    core = _core(active=True)
    inputs, _, _ = _inputs(core)
    a = core.generate(inputs, max_new_tokens=12, use_cache=True)
    b = core.generate(inputs, max_new_tokens=12, use_cache=False)
    assert a.cot_ids.shape == (2, 12)
    assert torch.equal(a.cot_ids, b.cot_ids) and torch.equal(a.cot_mask, b.cot_mask)
    assert a.cot_text == b.cot_text
    torch.testing.assert_close(a.hidden, b.hidden, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(a.action_tokens, b.action_tokens, rtol=1e-4, atol=1e-5)


def _generate(core, inputs, decode, **kw):
    core.cfg = replace(core.cfg, decode=decode)
    return core.generate(inputs, **kw)


@pytest.mark.parametrize("family", ["qwen2", "llama"])
def test_lean_decoding_equals_the_transformers_forward_token_for_token(family):
    # Batch of two with a padded instruction and a sample with masked Gaussians; merged LoRA, open gates.
    core = _core(_cfg(family), active=True)
    inputs, _, _ = _inputs(core)
    lean = _generate(core, inputs, "lean", max_new_tokens=16)
    ref = _generate(core, inputs, "transformers", max_new_tokens=16)
    assert lean.cot_ids.shape == (2, 16) and len(set(lean.cot_ids[0].tolist())) >= 3  # not one repeated token
    assert torch.equal(lean.cot_ids, ref.cot_ids) and torch.equal(lean.cot_mask, ref.cot_mask)
    assert torch.equal(lean.hidden_mask, ref.hidden_mask)
    torch.testing.assert_close(lean.hidden, ref.hidden, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(lean.action_tokens, ref.action_tokens, rtol=1e-4, atol=1e-5)


def test_lean_decoding_stops_rows_at_eos_like_the_transformers_forward():
    core = _core(active=True)
    eos = core.tokenizer.eos_token_id
    inputs, _, _ = _inputs(core)
    second = int(_generate(core, inputs, "transformers", max_new_tokens=2).cot_ids[1, 1])
    with torch.no_grad():  # row 1 now ends at its second token, row 0 goes on with a padded neighbour
        core.lm.lm_head.weight[eos] = 10.0 * core.lm.lm_head.weight[second]
    ref = _generate(core, inputs, "transformers", max_new_tokens=12)
    lean = _generate(core, inputs, "lean", max_new_tokens=12)
    assert (ref.cot_ids == eos).any() and not ref.cot_mask.all()
    assert torch.equal(lean.cot_ids, ref.cot_ids) and torch.equal(lean.cot_mask, ref.cot_mask)
    torch.testing.assert_close(lean.hidden, ref.hidden, rtol=1e-4, atol=1e-5)


def test_lean_decoder_follows_a_weight_update():
    # Its merged weights are a copy: an in-place update (an optimizer step) must rebuild them.
    core = _core(active=True)
    inputs, _, _ = _inputs(core)
    before = _generate(core, inputs, "lean", max_new_tokens=10)
    with torch.no_grad():
        for name, p in core.named_parameters():
            if "lora_B" in name or name.endswith("mlp.down_proj.weight"):
                p.mul_(-1.5)
    after = _generate(core, inputs, "lean", max_new_tokens=10)
    ref = _generate(core, inputs, "transformers", max_new_tokens=10)
    assert not torch.equal(before.cot_ids, after.cot_ids)
    assert torch.equal(after.cot_ids, ref.cot_ids)
    torch.testing.assert_close(after.action_tokens, ref.action_tokens, rtol=1e-4, atol=1e-5)
    # a load that replaces the Parameter objects (assign=True) is seen as well
    core.load_state_dict(_core(seed=5, active=True).state_dict(), assign=True)
    loaded = _generate(core, inputs, "lean", max_new_tokens=10)
    assert torch.equal(loaded.cot_ids, _generate(core, inputs, "transformers", max_new_tokens=10).cot_ids)
    assert not torch.equal(loaded.cot_ids, after.cot_ids)


def test_compiled_lean_decoding_equals_the_transformers_forward():
    # decode="compiled": the lean step through torch.compile (C++ on this CPU), a fixed K/V capacity so
    # that instructions of another length reuse the compiled step.
    core = _core(_cfg(decode="compiled"), active=True)
    for instructions in (("pick up the cube", "open it"), ("go", "push the block to the left")):
        inputs, _, _ = _inputs(core, instructions=instructions)
        compiled = _generate(core, inputs, "compiled", max_new_tokens=10)
        ref = _generate(core, inputs, "transformers", max_new_tokens=10)
        assert torch.equal(compiled.cot_ids, ref.cot_ids) and torch.equal(compiled.cot_mask, ref.cot_mask)
        torch.testing.assert_close(compiled.hidden, ref.hidden, rtol=1e-4, atol=1e-5)


def test_lean_decoding_of_an_unsupported_lm_is_a_clear_error():
    with pytest.raises(ValueError, match="reasoning.decode='transformers'"):
        _core(_cfg("gemma", decode="lean"))


def test_generation_stops_at_eos_and_matches_teacher_forced_forward():
    core = _core(active=True)
    eos = core.tokenizer.eos_token_id
    inputs, _, _ = _inputs(core)
    third = int(core.generate(inputs, max_new_tokens=3).cot_ids[0, 2])
    with torch.no_grad():  # EOS now outscores the token sample 0 chose third, so sample 0 stops by step 3
        core.lm.lm_head.weight[eos] = 10.0 * core.lm.lm_head.weight[third]
    gen = core.generate(inputs, max_new_tokens=10)
    assert (gen.cot_ids[0] == eos).any()
    forced = core(replace(inputs, cot_ids=gen.cot_ids, cot_mask=gen.cot_mask))
    assert gen.hidden.shape == forced.hidden.shape and torch.equal(gen.hidden_mask, forced.hidden_mask)
    valid = gen.hidden_mask
    torch.testing.assert_close(gen.hidden[valid], forced.hidden[valid], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(gen.action_tokens, forced.action_tokens, rtol=1e-4, atol=1e-5)
    for row, keep in zip(gen.cot_ids, gen.cot_mask, strict=True):  # nothing valid after an EOS
        hits = (row == eos).nonzero()
        if len(hits):
            assert not keep[int(hits[0]) + 1 :].any()


def test_cot_loss_ignores_prompt_padding_and_action_query_positions():
    core = _core(active=True)
    inputs, ci, cm = _inputs(core)
    out = core(replace(inputs, cot_ids=ci, cot_mask=cm))
    # Hand computation from full-sequence logits: only positions that predict a valid CoT token count.
    p = inputs.pooled.shape[1] + inputs.instruction_ids.shape[1] + 1
    logp = torch.log_softmax(core.logits(out.hidden), -1)
    terms = [-logp[b, p - 1 + t, ci[b, t]] for b in range(2) for t in range(ci.shape[1]) if cm[b, t]]
    torch.testing.assert_close(out.cot_loss, torch.stack(terms).mean(), rtol=1e-5, atol=1e-6)
    # Garbage at padded instruction / CoT positions and other action queries leave L_CoT unchanged.
    noisy = replace(inputs, instruction_ids=inputs.instruction_ids.masked_fill(~inputs.instruction_mask, 77))
    with torch.no_grad():
        core.action_queries.normal_()
    again = core(replace(noisy, cot_ids=ci.masked_fill(~cm, 55), cot_mask=cm))
    torch.testing.assert_close(again.cot_loss, out.cot_loss, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(again.action_tokens, out.action_tokens)


def test_cot_loss_gradient_reaches_raw_gaussian_tokens():
    core = _core()
    inputs, ci, cm = _inputs(core)
    raw = inputs.raw_tokens.clone().requires_grad_(True)
    core(replace(inputs, raw_tokens=raw, cot_ids=ci, cot_mask=cm)).cot_loss.backward()
    gates = [p for n, p in core.named_parameters() if n.endswith(".gate")]
    assert all(g.grad.abs() > 0 for g in gates)  # zero-initialised gates still learn
    assert raw.grad.abs().max() == 0  # exactly no effect at initialisation
    with torch.no_grad():  # one SGD step on the gates, as stage 2 takes
        for g in gates:
            g -= 1.0 * g.grad.sign()
    raw.grad = None
    core(replace(inputs, raw_tokens=raw, cot_ids=ci, cot_mask=cm)).cot_loss.backward()
    valid = inputs.raw_mask
    assert raw.grad[valid].abs().amax(-1).min() > 0  # every valid Gaussian token receives gradient
    assert raw.grad[~valid].abs().max() == 0  # masked ones none


def test_lora_sits_only_on_self_attention_and_psi():
    core = _core()
    cfg = core.cfg
    roles = core.parameter_roles()
    lora = [p for n, p in core.named_parameters() if roles[n] in ("lm_lora", "projector_lora")]
    lora_modules = {n.rsplit(".lora_", 1)[0] for n, r in roles.items() if r in ("lm_lora", "projector_lora")}
    projections = ("q_proj", "k_proj", "v_proj", "o_proj")
    lm_attn = {
        f"lm.{n}" for n, _ in core.lm.named_modules() if n.endswith(projections) and ".self_attn." in n
    }
    psi = {f"projector.{n}" for n, m in core.projector.named_modules() if hasattr(m, "base_layer")}
    assert len(lm_attn) == 4 * 2 and len(psi) == 4 * cfg.projector_layers + 1
    assert lora_modules == lm_attn | psi
    bases = [m.base_layer for n, m in core.named_modules() if n in lora_modules]
    expected = sum(cfg.lora_r * (m.in_features + m.out_features) for m in bases)
    assert sum(p.numel() for p in lora) == expected
    assert not any("lora" in n for n, _ in core.named_parameters() if ".cross_attn." in n or "mlp" in n)


def test_frozen_base_stays_bit_identical_after_an_adapter_step():
    core = _core().train()
    inputs, ci, cm = _inputs(core)
    roles = core.parameter_roles()
    lora = [p for n, p in core.named_parameters() if roles[n] in ("lm_lora", "projector_lora")]
    for p in core.parameters():
        p.requires_grad_(False)
    for p in lora:
        p.requires_grad_(True)
    before = {n: p.detach().clone() for n, p in core.named_parameters()}
    opt = torch.optim.AdamW(lora, lr=1e-2, weight_decay=0.1)
    core(replace(inputs, cot_ids=ci, cot_mask=cm)).cot_loss.backward()
    opt.step()
    changed = {n for n, p in core.named_parameters() if not torch.equal(p, before[n])}
    assert changed and all("lora_" in n for n in changed)
    assert any("lora_B" in n for n in changed)


def test_parameter_roles_partition_every_parameter_once():
    core = _core()
    roles = core.parameter_roles()
    assert sorted(roles) == sorted(n for n, _ in core.named_parameters())
    groups = {r: {n for n, role in roles.items() if role == r} for r in set(roles.values())}
    assert set(groups) == {
        "lm_lora",
        "projector_lora",
        "cot_cross_attention",
        "projector_base",
        "lm_base",
        "embeddings",
    }
    assert set(groups["embeddings"]) == {"action_queries", "state_proj.weight", "state_proj.bias"}
    assert "raw_proj.weight" in groups["cot_cross_attention"]
    assert all(n.startswith("projector.") for n in groups["projector_base"])
    assert "lm.model.embed_tokens.weight" in groups["lm_base"]


def test_batched_sequences_of_different_lengths_match_one_at_a_time():
    core = _core(active=True)
    inputs, ci, cm = _inputs(core, ("pick up the red cube please", "go"), cots=("ab", "a longer chain"))
    both = core(replace(inputs, cot_ids=ci, cot_mask=cm))
    gen = core.generate(inputs, max_new_tokens=6)
    for i in range(2):
        n = int(cm[i].sum())
        one = core(replace(_row(inputs, i), cot_ids=ci[i : i + 1, :n], cot_mask=cm[i : i + 1, :n]))
        torch.testing.assert_close(both.hidden[i][both.hidden_mask[i]], one.hidden[0], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(both.action_tokens[i], one.action_tokens[0], rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(both.cot_nll[i, :n], one.cot_nll[0], rtol=1e-4, atol=1e-5)
        gen_one = core.generate(_row(inputs, i), max_new_tokens=6)
        assert torch.equal(gen.cot_ids[i][gen.cot_mask[i]], gen_one.cot_ids[0][gen_one.cot_mask[0]])
        torch.testing.assert_close(gen.action_tokens[i], gen_one.action_tokens[0], rtol=1e-4, atol=1e-5)


def test_no_cot_ablation_drops_the_chain_and_its_loss():
    core = _core(_cfg(use_cot=False))
    inputs, ci, cm = _inputs(core)
    out = core(inputs)
    li = inputs.instruction_ids.shape[1]
    assert out.cot_loss.item() == 0.0 and out.hidden.shape == (2, N_G + li + 1 + 3, 32)
    gen = core.generate(inputs)
    assert gen.cot_ids.shape == (2, 0) and gen.cot_text == ["", ""]
    torch.testing.assert_close(gen.action_tokens, out.action_tokens, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="use_cot"):
        core(replace(inputs, cot_ids=ci, cot_mask=cm))


def test_inputs_are_named_and_generate_takes_no_targets():
    core = _core()
    inputs, ci, cm = _inputs(core)
    with pytest.raises(TypeError):  # keyword-only: no fixed order of seven tensors to get wrong
        ReasoningInputs(inputs.pooled, inputs.semantic, inputs.raw_tokens, inputs.raw_mask)
    with pytest.raises(ValueError, match="cot_ids are the targets of the teacher-forced forward"):
        core.generate(replace(inputs, cot_ids=ci, cot_mask=cm))
    # cot_mask=None: every target token counts
    full = core(replace(inputs, cot_ids=ci, cot_mask=torch.ones_like(cm)))
    torch.testing.assert_close(core(replace(inputs, cot_ids=ci)).cot_loss, full.cot_loss, rtol=0, atol=0)


def test_state_dict_names_are_stable_across_constructions():
    a, b = _core(seed=0), _core(copy.deepcopy(_cfg(cot_gate_init=0.0)), seed=1)
    assert list(a.state_dict()) == list(b.state_dict())
    b.load_state_dict(a.state_dict())
    inputs, ci, cm = _inputs(a)
    want = a(replace(inputs, cot_ids=ci, cot_mask=cm)).cot_loss
    torch.testing.assert_close(b(replace(inputs, cot_ids=ci, cot_mask=cm)).cot_loss, want)


def test_vocab_too_small_for_the_tokenizer_is_a_clear_error():
    cfg = _cfg()
    cfg.lm_config["vocab_size"] = 100
    with pytest.raises(ValueError, match="vocab_size"):
        ReasoningCore(cfg, token_dim=D_G, semantic_dim=C, state_dim=S)


def test_sample_without_valid_gaussians_gets_no_cross_attention_update():
    core = _core(active=True)
    inputs, ci, cm = _inputs(core)
    inputs.raw_mask[1] = False
    out = core(replace(inputs, cot_ids=ci, cot_mask=cm))
    noisy = inputs.raw_tokens.clone()
    noisy += 3.0  # every token of both samples moves
    again = core(replace(inputs, raw_tokens=noisy, cot_ids=ci, cot_mask=cm))
    assert torch.isfinite(out.hidden).all()
    torch.testing.assert_close(again.hidden[1], out.hidden[1], rtol=0, atol=0)
    assert not torch.allclose(again.hidden[0], out.hidden[0])  # sample 0 still sees its Gaussians


def test_state_dict_holds_each_tensor_once():
    sd = _core().state_dict()
    assert len({t.data_ptr() for t in sd.values()}) == len(sd)
    assert all(k.startswith(("lm.", "projector.", "raw_proj.", "state_proj.", "action_queries")) for k in sd)


def test_tiny_preset_overfits_one_chain_and_generates_it_back():
    from lerobot_gstvla.dacot.schema import DaCoT, parse, render
    from lerobot_gstvla.model.presets import tiny_reasoning_config

    torch.manual_seed(0)
    cfg = tiny_reasoning_config()
    core = ReasoningCore(cfg, token_dim=D_G, semantic_dim=C, state_dim=S)
    record = DaCoT(
        centroid=(0.15, -0.08, 0.42), contact_offset=(0.0, 0.01, -0.03), grasp=(0.0, 0.0, 0.05, 0.0, 0.0, 0.1)
    )
    inputs, _, _ = _inputs(core, instructions=("pick up the red cube",), cots=("x",))
    ci, cm = encode_cot(core.tokenizer, [render(record)], cfg.max_cot_tokens)
    opt = torch.optim.Adam(core.parameters(), lr=3e-3)
    for _ in range(40):
        opt.zero_grad()
        loss = core(replace(inputs, cot_ids=ci, cot_mask=cm)).cot_loss
        loss.backward()
        opt.step()
    assert loss.item() < 0.05
    gen = core.eval().generate(inputs)
    assert torch.equal(gen.cot_ids[0][gen.cot_mask[0]], ci[0])  # stops at EOS
    assert gen.cot_text == [render(record)] and parse(gen.cot_text[0]).record == record
