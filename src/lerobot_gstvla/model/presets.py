"""The two model presets.

- ``paper``: the paper's numbers of docs/method.md (the config defaults) with backbones loaded by name
  from the Hub (SigLIP So400m/14-224, Qwen2.5-0.5B; depth from the observation, or Depth Anything V2
  metric).
  ``paper_model_config(random_init=True)`` builds the same architecture from configs with random
  weights, so shapes, parameter counts and latency can be checked offline.
- ``tiny``: runs offline on a 2-core CPU in seconds: EfficientNet-Lite0 ImageNet features (weights
  shipped in a PyPI wheel) at 128 px (an 8 x 8 patch grid), small widths everywhere, a 2-block Qwen2
  with random weights and the DA-CoT byte-level BPE tokenizer (no files), depth from the observation,
  and the renderer's exact perpendicular ray distance on 1024 random rays per image.
"""

from __future__ import annotations

from dataclasses import replace

from .config import ActionExpertConfig, EncoderConfig, GSTConfig, GSTVLAModelConfig, RenderConfig
from .reasoning import QWEN25_05B_CONFIG, tiny_reasoning_config

PRESETS = ("paper", "tiny")


def paper_model_config(
    state_dim: int = 7, action_dim: int = 7, random_init: bool = False
) -> GSTVLAModelConfig:
    cfg = GSTVLAModelConfig(state_dim=state_dim, action_dim=action_dim)
    if random_init:
        cfg.encoder = replace(cfg.encoder, semantic_random_init=True, depth_random_init=True)
        cfg.reasoning = replace(cfg.reasoning, lm_config=dict(QWEN25_05B_CONFIG), tokenizer="dacot_bpe")
    return cfg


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
        expert=ActionExpertConfig(width=128, num_layers=2, num_heads=4, num_experts=4, expert_hidden=256),
        state_dim=state_dim,
        action_dim=action_dim,
    )


def model_config_for(preset: str, state_dim: int, action_dim: int) -> GSTVLAModelConfig:
    if preset == "paper":
        return paper_model_config(state_dim, action_dim)
    if preset == "tiny":
        return tiny_model_config(state_dim, action_dim)
    raise ValueError(f"unknown preset {preset!r}; expected one of {PRESETS}")
