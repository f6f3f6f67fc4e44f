"""The two model presets.

- ``paper``: the paper's numbers of docs/method.md (the config defaults) with backbones loaded by name
  from the Hub (SigLIP So400m/14-224, Qwen2.5-0.5B; depth from the observation, or Depth Anything V2
  metric); the DA-CoT decoded through the LM's own forward (``PAPER_DECODE``).
  ``paper_model_config(random_init=True)`` builds the same architecture from configs with random
  weights, so shapes, parameter counts and latency can be checked offline.
- ``tiny``: runs offline on a 2-core CPU in seconds: EfficientNet-Lite0 ImageNet features (weights
  shipped in a PyPI wheel) at 128 px (an 8 x 8 patch grid), small widths everywhere, a 2-block Qwen2
  with random weights and the DA-CoT byte-level BPE tokenizer (no files), decoded by the lean step
  (``TINY_DECODE``), depth from the observation, and the renderer's exact perpendicular ray distance on
  1024 random rays per image.
"""

from __future__ import annotations

from dataclasses import replace

from lerobot_gstvla.model.config import (
    ActionExpertConfig,
    EncoderConfig,
    GSTConfig,
    GSTVLAModelConfig,
    ReasoningConfig,
    RenderConfig,
)

PRESETS = ("paper", "tiny")

# Policy settings (GSTVLAConfig fields outside the model sections) of the tiny preset. Stage 2 trains the
# random LM's base as well (GSTVLAConfig.stage2_train_lm_base): at 2e-3 the DA-CoT template is learned in
# about 150 steps of batch 8-16 (tests/test_stage2_learns.py); 5e-4 learns it several times slower.
TINY_POLICY = {
    "n_action_steps": 5,
    "scheduler_warmup_steps": 20,
    "scheduler_decay_steps": 2000,
    "stage1_lr": 1e-3,
    "stage2_lr": 2e-3,
    "stage3_lr": 2e-4,
    "feature_cache_mb": 2048,
}
# (optimizer steps, batch per process) of each stage's ready lerobot-train file (policies_config/). The
# paper's 256 / 128 / 64 on 8 GPUs are 32 / 16 / 8 per GPU (LeRobot has no gradient accumulation).
STAGE_SCHEDULES = {
    "paper": {1: (80_000, 32), 2: (40_000, 16), 3: (20_000, 8)},
    "tiny": {1: (1000, 16), 2: (500, 16), 3: (300, 16)},
}


# reasoning.decode of each preset, as measured (docs/speed.md §2): the lean step (model/decoding.py) is
# 2.6x faster per token than transformers' forward on the tiny preset on the CPU, but only 10 % at the
# paper size on the CPU, and it is unmeasured on a GPU, where the paper preset runs: that preset keeps
# the LM's own forward until a GPU measurement (python -m lerobot_gstvla.bench.gpu) says otherwise.
PAPER_DECODE = "transformers"
TINY_DECODE = "lean"


def paper_reasoning_config() -> ReasoningConfig:
    """The paper preset's reasoning section: the config defaults (Qwen2.5-0.5B by name, LoRA 16/32, ...)
    with ``decode=PAPER_DECODE``."""
    return ReasoningConfig(decode=PAPER_DECODE)


def tiny_reasoning_config() -> ReasoningConfig:
    """Offline preset: a 2-block Qwen2 of width 128 with random weights and the dacot_bpe tokenizer."""
    return ReasoningConfig(
        lm_name=None,
        lm_config={
            "model_type": "qwen2",
            "hidden_size": 128,
            "intermediate_size": 256,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "vocab_size": 1024,
            "max_position_embeddings": 1024,
            "tie_word_embeddings": True,
        },
        tokenizer="dacot_bpe",
        bpe_vocab_size=1024,
        projector_heads=4,
        cot_cross_attn_heads=4,
        num_action_queries=8,
        max_cot_tokens=96,
        decode=TINY_DECODE,
    )


QWEN25_05B_CONFIG = {
    "model_type": "qwen2",
    "hidden_size": 896,
    "intermediate_size": 4864,
    "num_hidden_layers": 24,
    "num_attention_heads": 14,
    "num_key_value_heads": 2,
    "vocab_size": 151936,
    "max_position_embeddings": 32768,
    "rope_theta": 1000000.0,
    "rms_norm_eps": 1e-6,
    "tie_word_embeddings": True,
}  # Qwen/Qwen2.5-0.5B's architecture, for random-weight paper-size checks without the Hub


def paper_model_config(
    state_dim: int = 7, action_dim: int = 7, random_init: bool = False
) -> GSTVLAModelConfig:
    cfg = GSTVLAModelConfig(state_dim=state_dim, action_dim=action_dim, reasoning=paper_reasoning_config())
    if random_init:
        cfg.encoder = replace(cfg.encoder, semantic_random_init=True, depth_random_init=True)
        cfg.reasoning = replace(cfg.reasoning, lm_config=dict(QWEN25_05B_CONFIG), tokenizer="dacot_bpe")
    return cfg


def fast_training(cfg: GSTVLAModelConfig) -> GSTVLAModelConfig:
    """``cfg`` on the training path measured fastest on a 2-core CPU (docs/speed.md §4.2, 1.3-1.9x per
    step, the same losses: §4.4): the fused renderer, the dense MoE dispatch and AdamW's fused kernel.
    The tiny preset's training files (``policies_config/tiny_stage1.json``) are written with it;
    ``GSTVLAConfig.tiny()`` keeps the plain path, because the fused renderer compiles for 5-8 s per batch
    shape in every process (more than a short script or a test trains). The paper preset keeps the plain
    path too: none of the three has been timed on a GPU yet (``make bench-gpu`` prints them)."""
    return replace(
        cfg,
        render=replace(cfg.render, fused=True),
        expert=replace(cfg.expert, moe_dispatch="dense"),
        loss=replace(cfg.loss, fused_adamw=True),
    )


def tiny_model_config(state_dim: int = 7, action_dim: int = 7) -> GSTVLAModelConfig:
    return GSTVLAModelConfig(
        encoder=EncoderConfig(
            semantic="efficientnet_lite0", semantic_name=None, depth_name=None, image_size=128
        ),
        gst=GSTConfig(mlp_hidden=(128, 64), opacity_hidden=64, token_dim=128, num_queries=32),
        # The exact ray-to-centre distance: with the paper's (t - c.d) proxy a Gaussian's falloff is
        # ~rho^4 / (4 t^2), so every Gaussian covers nearly every ray and L_depth barely localises them.
        render=RenderConfig(num_rays=1024, distance="perpendicular"),
        reasoning=tiny_reasoning_config(),
        # chunks executed open loop (TINY_POLICY's n_action_steps), not temporally ensembled
        expert=ActionExpertConfig(
            width=128,
            num_layers=2,
            num_heads=4,
            num_experts=4,
            expert_hidden=256,
            temporal_ensemble_coeff=None,
        ),
        state_dim=state_dim,
        action_dim=action_dim,
    )
