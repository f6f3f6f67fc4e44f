"""DA-CoT generation speed: the lean decode step, transformers' forward with its KV cache, and no cache.

For each preset the same prompt ([Z_tilde; instruction; e_s]) is decoded greedily for the same number of
tokens four ways: ``reasoning.decode="lean"`` (model/decoding.py), ``"compiled"`` (the same step through
torch.compile), ``"transformers"`` with the KV cache, and without any cache (every step re-runs the whole
sequence); each call includes the prefill and the action-query pass, and the script checks that all
give the same tokens. ``prefill`` rows time the
same call with one new token; the marginal per-token cost is (ms(n) - ms(1)) / (n - 1), and ``of_bound``
compares it with reading every LM weight once per token at this machine's measured copy bandwidth.
Weights are random (the paper-size LM is Qwen2.5-0.5B's architecture built from its config), which
changes nothing about speed.

    python -m lerobot_gstvla.bench.generation [--quick]
"""

from __future__ import annotations

from dataclasses import replace

import torch

from lerobot_gstvla.bench.cli import section_main
from lerobot_gstvla.bench.timing import memory_bandwidth_gbs, time_ms
from lerobot_gstvla.model.config import ReasoningConfig
from lerobot_gstvla.model.presets import QWEN25_05B_CONFIG, tiny_reasoning_config
from lerobot_gstvla.model.reasoning import ReasoningCore, ReasoningInputs
from lerobot_gstvla.model.text import build_tokenizer, encode_instructions

INSTRUCTION = "pick up the red cube and place it in the bowl"


def _presets(quick: bool) -> list[dict]:
    paper = ReasoningConfig(lm_name=None, lm_config=dict(QWEN25_05B_CONFIG), tokenizer="dacot_bpe")
    return [
        # Tiny: GST width 64, 32 pooled tokens, 7 x 7 EfficientNet-Lite0 patches of width 1280.
        {
            "preset": "tiny",
            "cfg": tiny_reasoning_config(),
            "token_dim": 64,
            "semantic_dim": 1280,
            "n_g": 32,
            "n_p": 49,
            "tokens": 80,
            "repeats": 3 if quick else 10,
        },
        # Paper: d_g 768, N_g 128, N_p 256 SigLIP patches of width 1152; the Qwen tokenizer is not offline,
        # so the prompt is tokenised with dacot_bpe (only its length matters here).
        {
            "preset": "paper_qwen2.5_0.5b",
            "cfg": paper,
            "token_dim": 768,
            "semantic_dim": 1152,
            "n_g": 128,
            "n_p": 256,
            "tokens": 8 if quick else 32,
            "repeats": 1,
        },
    ]


def run(quick: bool) -> list[dict]:
    rows = []
    for p in _presets(quick):
        torch.manual_seed(0)
        cfg: ReasoningConfig = p["cfg"]
        tokenizer = build_tokenizer(cfg) if cfg.tokenizer != "lm" else None
        core = ReasoningCore(cfg, p["token_dim"], p["semantic_dim"], state_dim=7, tokenizer=tokenizer).eval()
        ids, mask = encode_instructions(core.tokenizer, [INSTRUCTION], cfg.max_instruction_tokens)
        inputs = ReasoningInputs(
            pooled=torch.randn(1, p["n_g"], p["token_dim"]),  # (1, N_g, d_g)
            semantic=torch.randn(1, p["n_p"], p["semantic_dim"]),  # (1, N_p, C)
            raw_tokens=torch.randn(1, p["n_p"], p["token_dim"]),  # (1, N_p, d_g)
            raw_mask=torch.ones(1, p["n_p"], dtype=torch.bool),
            instruction_ids=ids,
            instruction_mask=mask,
            state=torch.randn(1, 7),
        )
        n = p["tokens"]
        prompt = p["n_g"] + ids.shape[1] + 1
        core.generate(inputs, max_new_tokens=2)  # warm-up
        prefill_ms = time_ms(
            lambda core=core, inputs=inputs: core.generate(inputs, max_new_tokens=1), p["repeats"], warmup=0
        ).min_ms
        results = {}
        modes = (("lean", True), ("compiled", True), ("transformers", True), ("transformers", False))
        for mode, cache in modes:
            core.cfg = replace(core.cfg, decode=mode)
            t = time_ms(
                lambda c=cache, core=core, inputs=inputs, n=n: core.generate(
                    inputs, max_new_tokens=n, use_cache=c
                ),
                p["repeats"],
                warmup=1 if mode == "compiled" else 0,  # the first compiled call compiles
            )
            results[mode, cache] = (t.min_ms, t.result.cot_ids)
        first = results["lean", True][1]
        if not all(torch.equal(first, r[1]) for r in results.values()):
            raise RuntimeError(f"{p['preset']}: the decoding paths disagree on the greedy tokens")
        generated = int(first.shape[1])
        # the bound of reading every LM weight once per token at this machine's copy bandwidth
        lm_bytes = sum(t.numel() * t.element_size() for t in core.lm.parameters())
        bound = memory_bandwidth_gbs("cpu", mb=256) * 1e9 / lm_bytes
        base = {"preset": p["preset"], "prompt_tokens": prompt, "threads": torch.get_num_threads()}
        rows.append(
            dict(name="prefill+actions", **base, kv_cache=True, new_tokens=1, ms=round(prefill_ms, 1))
        )
        uncached = results["transformers", False][0]
        for (mode, cache), (ms, _) in results.items():
            per_token = (ms - prefill_ms) / max(generated - 1, 1)
            rows.append(
                dict(
                    name="dacot_generation",
                    **base,
                    decode=mode,
                    kv_cache=cache,
                    new_tokens=generated,
                    ms=round(ms, 1),
                    tokens_per_s=round(generated / ms * 1000.0, 1),
                    ms_per_token=round(per_token, 3),
                    speedup=round(uncached / ms, 2),
                    of_bound=round(1e3 / per_token / bound, 3),
                    bound_tokens_per_s=round(bound, 1),
                )
            )
        del core
    return rows


COLUMNS = (
    "name",
    "preset",
    "decode",
    "kv_cache",
    "prompt_tokens",
    "new_tokens",
    "ms",
    "tokens_per_s",
    "ms_per_token",
    "speedup",
    "of_bound",
    "bound_tokens_per_s",
    "threads",
)

if __name__ == "__main__":
    section_main("reasoning", columns={k: k for k in COLUMNS})
