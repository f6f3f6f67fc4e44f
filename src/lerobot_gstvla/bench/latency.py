"""Control-loop latency of one full GST-VLA inference, broken down as in the paper.

encode (frozen encoders) + GST + DA-CoT (KV-cached greedy generation of up to ``COT_TOKENS`` tokens,
then the action queries) + flow ODE (10 Euler steps) = total. Each phase is timed inside
``GSTVLAModel.sample_actions``; the total is timed around the call, so the parts and the total are
separate measurements and the table shows both. Batch 1, medians over the repeats. The paper
preset is built from configs with random weights (SigLIP So400m/14, Qwen2.5-0.5B architecture), so
it needs no download; its untrained LM may stop before ``COT_TOKENS`` (the row says how many it made).

The camera rows time the same inference with one and with two cameras (docs/method.md §9: both
cameras encoded and lifted, the tokens of both pooled and cross-attended), and their ratio.

    python -m lerobot_gstvla.bench.latency [--quick]
"""

from __future__ import annotations

import statistics

import torch

from lerobot_gstvla.bench.cli import section_main
from lerobot_gstvla.bench.timing import time_ms
from lerobot_gstvla.model.gstvla import GSTVLAModel, ModelInputs
from lerobot_gstvla.model.presets import paper_model_config, tiny_model_config
from lerobot_gstvla.model.text import encode_instructions

COT_TOKENS = 80  # the paper's "about 80 tokens"
PHASES = ("encode", "gst", "cot", "ode")


def _inputs(model: GSTVLAModel) -> ModelInputs:
    g = torch.Generator().manual_seed(0)
    s, V = model.cfg.encoder.image_size, model.cfg.num_cameras
    ids, mask = encode_instructions(
        model.tokenizer,
        ["pick up the red cube and move it to the purple target"],
        model.cfg.reasoning.max_instruction_tokens,
    )
    f = s / (2 * 0.397)  # a 43.3 degree field of view
    K = torch.tensor([[[f, 0, s / 2], [0, f, s / 2], [0, 0, 1.0]]])
    views = (1,) if V == 1 else (1, V)  # one camera: the (B, 3, H, W) layout
    poses = None
    if model.cfg.camera_poses:  # the second camera 0.3 m to the side of the first
        poses = torch.eye(4).repeat(1, V, 1, 1)
        poses[0, 1:, 0, 3] = 0.3
    return ModelInputs(
        images=torch.rand(*views, 3, s, s, generator=g),
        intrinsics=K if V == 1 else K[:, None].expand(1, V, 3, 3),
        state=torch.randn(1, model.cfg.state_dim, generator=g),
        instruction_ids=ids,
        instruction_mask=mask,
        depth=0.6 + torch.rand(*views, 1, s, s, generator=g),
        camera_poses=poses,
    )


def measure_latency(model: GSTVLAModel, x: ModelInputs, repeats: int, device=None, **sample_kwargs):
    """Medians of the phases (ms), the median total timed around the call (ms) and the CoT tokens made,
    over ``repeats`` calls of ``model.sample_actions(x, **sample_kwargs)`` after one warm-up; with a
    CUDA ``device``, its queued work is waited for before each clock read."""
    model.sample_actions(x, **sample_kwargs)  # warm-up
    phases: list[dict[str, float]] = []

    def call():
        phases.append({})
        return model.sample_actions(x, timings=phases[-1], **sample_kwargs)

    total = time_ms(call, repeats, warmup=0, device=device)
    med = {p: statistics.median(t[p] for t in phases) for p in PHASES}
    return med, total.median_ms, int(total.result.reasoning.cot_mask.sum())


def latency_rows(preset: str, repeats: int) -> list[dict]:
    torch.manual_seed(0)
    cfg = tiny_model_config(8, 4) if preset == "tiny" else paper_model_config(random_init=True)
    cfg.reasoning.max_cot_tokens = COT_TOKENS
    model = GSTVLAModel(cfg).eval()
    med, total, tokens = measure_latency(model, _inputs(model), repeats)
    rows = [{"name": f"latency {p}", "preset": preset, "ms": med[p]} for p in PHASES]
    rows[2]["cot_tokens"] = tokens
    rows[2]["ms_per_token"] = med["cot"] / max(tokens, 1)
    rows.append({"name": "latency sum of parts", "preset": preset, "ms": sum(med.values())})
    rows.append(
        {"name": "latency total (timed around the call)", "preset": preset, "ms": total, "hz": 1e3 / total}
    )
    return rows


def camera_rows(preset: str, repeats: int) -> list[dict]:
    """Total inference latency with one and with two cameras (poses given), and the ratio."""
    rows = []
    for cams in (1, 2):
        torch.manual_seed(0)
        cfg = tiny_model_config(8, 4) if preset == "tiny" else paper_model_config(random_init=True)
        cfg.reasoning.max_cot_tokens = COT_TOKENS
        cfg.num_cameras, cfg.camera_poses = cams, cams > 1
        model = GSTVLAModel(cfg).eval()
        med, total, tokens = measure_latency(model, _inputs(model), repeats)
        rows.append(
            {
                "name": f"latency, {cams} camera{'s' if cams > 1 else ''}",
                "preset": preset,
                "ms": total,
                "encode_gst_ms": med["encode"] + med["gst"],
                "cot_tokens": tokens,
                "cot_ms": med["cot"],
            }
        )
    rows[1]["x_one_camera"] = rows[1]["ms"] / rows[0]["ms"]
    return rows


def run(quick: bool = False) -> list[dict]:
    rows = latency_rows("tiny", 3 if quick else 10)
    rows += camera_rows("tiny", 3 if quick else 10)
    if not quick:
        rows += latency_rows("paper", 2)
        rows += camera_rows("paper", 2)
    for r in rows:
        r["section"] = "latency"
    return rows


if __name__ == "__main__":
    section_main("latency")
