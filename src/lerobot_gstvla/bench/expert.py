"""Benchmark rows for the flow-matching action expert and the frozen encoders, batch 1.

- Flow ODE: 10 Euler steps of a 10-step chunk (the context keys/values are projected once per chunk),
  for a tiny expert and the paper expert (d_e 512, 6 layers, 8 experts top-2, hidden 2048) with
  d_vlm = 896 (Qwen2.5-0.5B) and 337 context tokens (128 spatial + 48 instruction + 1 state + 160 CoT).
- One training step (flow loss forward + backward) of the paper expert at batch 8 (full mode only).
- Encoders at 224 px: EfficientNet-Lite0 with the wheel's ImageNet weights, and SigLIP So400m/14-224
  built from its config with random weights (same compute as the real one; full mode only).

    python -m lerobot_gstvla.bench.expert [--quick]   # columns: component | ms | params (M)
"""

from __future__ import annotations

import torch

from lerobot_gstvla.bench.cli import section_main
from lerobot_gstvla.bench.timing import time_ms
from lerobot_gstvla.model.action_expert import FlowMatchingActionExpert
from lerobot_gstvla.model.config import ActionExpertConfig, EncoderConfig
from lerobot_gstvla.model.encoders import build_semantic_encoder

STATE, ACTION, PAPER_VLM, PAPER_CONTEXT, ACTION_QUERIES = 7, 7, 896, 337, 16
TINY = ActionExpertConfig(width=64, num_layers=2, num_heads=4, num_experts=4, expert_hidden=128)


def params_m(module: torch.nn.Module) -> float:
    return sum(p.numel() for p in module.parameters()) / 1e6


def expert_inputs(batch: int, context_dim: int, context_len: int):
    g = torch.Generator().manual_seed(0)
    return (
        torch.randn(batch, STATE, generator=g),
        torch.randn(batch, context_len, context_dim, generator=g),
        torch.ones(batch, context_len, dtype=torch.bool),
        torch.randn(batch, ACTION_QUERIES, context_dim, generator=g),
    )


def flow_ode_row(
    name: str, cfg: ActionExpertConfig, context_dim: int, context_len: int, repeats: int
) -> dict:
    torch.manual_seed(0)
    expert = FlowMatchingActionExpert(cfg, ACTION, STATE, context_dim).eval()
    inputs = expert_inputs(1, context_dim, context_len)
    ms = time_ms(lambda: expert.sample(*inputs), repeats).median_ms
    return {
        "name": f"flow ODE ({cfg.num_inference_steps} Euler steps, chunk {cfg.chunk_size}), {name}",
        "ms": ms,
        "params_m": params_m(expert),
    }


def train_step_row(batch: int, repeats: int) -> dict:
    torch.manual_seed(0)
    cfg = ActionExpertConfig()
    expert = FlowMatchingActionExpert(cfg, ACTION, STATE, PAPER_VLM)
    inputs = expert_inputs(batch, PAPER_VLM, PAPER_CONTEXT)
    actions = torch.randn(batch, cfg.chunk_size, ACTION)
    pad = torch.zeros(batch, cfg.chunk_size, dtype=torch.bool)

    def step():
        loss, aux = expert.loss(actions, pad, *inputs)
        (loss + aux["load_balance_loss"]).backward()

    return {
        "name": f"flow loss fwd+bwd, paper expert, batch {batch}",
        "ms": time_ms(step, repeats).median_ms,
        "params_m": params_m(expert),
    }


def encoder_row(name: str, cfg: EncoderConfig, repeats: int) -> dict:
    torch.manual_seed(0)
    encoder = build_semantic_encoder(cfg)
    images = torch.rand(1, 3, cfg.image_size, cfg.image_size)
    ms = time_ms(lambda: encoder(images), repeats).median_ms
    gh, gw = encoder.grid_size(cfg.image_size, cfg.image_size)
    return {
        "name": f"encoder {name} at {cfg.image_size} px -> {gh}x{gw}x{encoder.feature_dim}",
        "ms": ms,
        "params_m": params_m(encoder),
    }


def run(quick: bool = False) -> list[dict]:
    repeats = 3 if quick else 10
    rows = [
        flow_ode_row("tiny expert (d 64, 2 layers, 4 experts)", TINY, 64, 64, repeats),
        flow_ode_row(
            f"paper expert, {PAPER_CONTEXT} context tokens",
            ActionExpertConfig(),
            PAPER_VLM,
            PAPER_CONTEXT,
            repeats,
        ),
        encoder_row(
            "efficientnet_lite0 (ImageNet weights)", EncoderConfig(semantic="efficientnet_lite0"), repeats
        ),
    ]
    if not quick:
        rows.append(train_step_row(8, 3))
        rows.append(
            encoder_row("SigLIP So400m/14 (random weights)", EncoderConfig(semantic_random_init=True), 3)
        )
    for row in rows:
        row["section"] = "expert"
    return rows


if __name__ == "__main__":
    section_main("expert", columns={"name": "component", "ms": "ms", "params_m": "params (M)"})
