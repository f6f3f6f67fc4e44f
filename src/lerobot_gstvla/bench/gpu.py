"""GPU benchmark of the paper preset: one script, one table, a few minutes on one CUDA device.

Builds the paper preset from configs with random weights (SigLIP So400m/14-224, Qwen2.5-0.5B
architecture, the paper's GST and action expert; nothing is downloaded) in ``--dtype`` (bf16 by
default) on ``--device`` and prints:

- the latency of one inference at batch 1, split into encode / GST / DA-CoT / flow ODE, with the total
  timed around the call (a separate measurement, not the sum of the parts); the DA-CoT is greedy
  generation of up to ``--cot_tokens`` tokens (the paper's "about 80"), the row says how many;
- DA-CoT decoding in tokens per second against the bound of reading the LM's weights once per token at
  this device's measured memory bandwidth (a large device-to-device copy);
- the render loss (L_depth, 224 x 224 rays x 256 Gaussians) forward + backward, and one full training
  step (every trainable part of stage 3, AdamW) at the paper's per-GPU batch, each with its peak memory;
- the same render loss with ``render.fused`` (compiled by torch.compile, Triton kernels on CUDA), last, so
  that a compile failure on a new machine loses only that row, which then shows the error.

The latency uses the preset's ``reasoning.decode`` (paper: ``transformers``, the LM's own forward; tiny:
``lean``, model/decoding.py); the decoding rows time both ``lean`` and ``transformers``, the comparison
that the paper preset's default waits for on a GPU (docs/speed.md §2).

    make bench-gpu            # = python -m lerobot_gstvla.bench.gpu
    python -m lerobot_gstvla.bench.gpu --device=cpu --preset=tiny --repeats=2   # a smoke run

Timings are medians over ``--repeats`` after one warm-up (``bench.timing.time_ms``); CUDA work is
synchronised before every clock read. Nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import torch

from lerobot_gstvla.analysis.tables import format_table
from lerobot_gstvla.bench.latency import PHASES, _inputs, measure_latency
from lerobot_gstvla.bench.timing import memory_bandwidth_gbs, peak_memory_mb, time_ms
from lerobot_gstvla.model.gstvla import GSTVLAModel, ModelInputs
from lerobot_gstvla.model.presets import paper_model_config, tiny_model_config
from lerobot_gstvla.model.render import depth_render_loss

PAPER_BATCH = 32  # stage 1 per-GPU batch of the paper's protocol (docs/method.md §7)


def _to(x: ModelInputs, device: torch.device, dtype: torch.dtype) -> ModelInputs:
    for name, value in vars(x).items():
        if isinstance(value, torch.Tensor):
            value = value.to(device)
            if value.is_floating_point() and name in ("images", "state", "actions"):
                value = value.to(dtype)
            setattr(x, name, value)
    return x


def _batch(model: GSTVLAModel, batch: int) -> ModelInputs:
    one = _inputs(model)
    x = ModelInputs(
        **{
            k: (v.expand(batch, *v.shape[1:]).clone() if isinstance(v, torch.Tensor) else v)
            for k, v in vars(one).items()
        }
    )
    g = torch.Generator().manual_seed(1)
    x.actions = torch.randn(batch, model.cfg.expert.chunk_size, model.cfg.action_dim, generator=g)
    x.action_is_pad = torch.zeros(batch, model.cfg.expert.chunk_size, dtype=torch.bool)
    text = "target centroid: (0.10, -0.05, 0.62) m; contact offset: (0.00, 0.00, 0.02) m"
    ids = model.tokenizer([text] * batch, return_tensors="pt", padding=True)
    x.cot_ids, x.cot_mask = ids["input_ids"], ids["attention_mask"].bool()
    return x


def run(device: str, dtype: str, preset: str, cot_tokens: int, batch: int, repeats: int) -> list[dict]:
    dev, dt = torch.device(device), getattr(torch, dtype)
    torch.manual_seed(0)
    cfg = tiny_model_config(8, 4) if preset == "tiny" else paper_model_config(random_init=True)
    cfg.reasoning.max_cot_tokens = cot_tokens
    model = GSTVLAModel(cfg).to(dev, dt).eval()
    rows: list[dict] = []

    # latency of one inference, batch 1
    x = _to(_inputs(model), dev, dt)
    med, total, tokens = measure_latency(model, x, repeats, device=dev)
    rows += [{"name": f"latency {p}", "ms": med[p]} for p in PHASES]
    rows.append(
        {
            "name": "latency total (timed around the call)",
            "ms": total,
            "hz": 1e3 / total,
            "cot_tokens": tokens,
        }
    )

    # DA-CoT decoding against the weight-reading bound
    lm = model.reasoning.lm
    lm_bytes = sum(p.numel() * p.element_size() for p in lm.parameters())
    bw = memory_bandwidth_gbs(dev, mb=256 if dev.type == "cpu" else 1024)
    bound = bw * 1e9 / lm_bytes
    # decode time per token: the DA-CoT phase minus a zero-token pass (prefix + action queries)
    prefix_only, _, _ = measure_latency(model, x, repeats, device=dev, generate_cot=False)
    per_token = max(med["cot"] - prefix_only["cot"], 1e-6) / max(tokens, 1)
    decode = model.reasoning.cfg.decode
    rows.append(
        {
            "name": "DA-CoT decoding",
            "ms": per_token,
            "tokens_per_s": 1e3 / per_token,
            "bound_tokens_per_s": bound,
            "of_bound": 1e3 / per_token / bound,
            "lm_weights_mb": lm_bytes / 2**20,
            "bandwidth_gbs": bw,
            "decode": decode,
        }
    )
    rows.append(_other_decode_row(model, x, repeats, dev, decode, prefix_only["cot"], bound))

    # render loss forward + backward at the paper's resolution and Gaussian count
    model.train()
    xb = _to(_batch(model, batch), dev, dt)
    with torch.no_grad():
        semantic, depth = model.encode(xb.images, xb.depth)
    field = model.tokenize(semantic, depth, xb.intrinsics).gst.field

    def render_step():
        leaves = [t.detach().requires_grad_(True) for t in (field.means, field.log_scales, field.opacities)]
        f = type(field)(*leaves, field.valid)
        loss, _ = depth_render_loss(f, depth, xb.intrinsics, cfg.render)
        loss.backward()

    ms = time_ms(render_step, repeats, device=dev).median_ms
    n_gauss = int(field.valid.shape[1])
    pairs = (
        batch * depth.shape[-1] * depth.shape[-2] * n_gauss
        if cfg.render.num_rays is None
        else batch * cfg.render.num_rays * n_gauss
    )
    rows.append(
        {
            "name": f"render loss fwd+bwd (batch {batch}, {n_gauss} Gaussians)",
            "ms": ms,
            "ray_gaussian_pairs_per_s": pairs / (ms / 1e3),
            "peak_mb": peak_memory_mb(render_step, dev),
        }
    )

    # one full training step (stage 3: every trainable part), AdamW
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-5)

    def train_step():
        loss, _ = model(xb)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    ms = time_ms(train_step, repeats, device=dev).median_ms
    rows.append(
        {
            "name": f"training step (batch {batch}, {sum(p.numel() for p in params) / 1e6:.0f} M trainable)",
            "ms": ms,
            "samples_per_s": batch / (ms / 1e3),
            "peak_mb": peak_memory_mb(train_step, dev),
        }
    )
    rows.append(_fused_render_row(render_step, cfg, dev, repeats, pairs, batch, n_gauss))
    for r in rows:
        r.update(section="gpu", preset=preset, dtype=dtype, device=device)
    return rows


def _other_decode_row(model, x, repeats, dev, decode, prefix_ms, bound) -> dict:
    """DA-CoT decoding per token with the other of ``lean`` and ``transformers`` (the same tokens, tested);
    an error (a device the lean step does not run on) is reported in the row, not raised."""
    other = "transformers" if decode == "lean" else "lean"
    name = f"DA-CoT decoding, decode={other}"
    core = model.reasoning
    preset_cfg = core.cfg
    core.cfg = replace(preset_cfg, decode=other)
    try:
        med, _, tokens = measure_latency(model, x, repeats, device=dev)
        per_token = max(med["cot"] - prefix_ms, 1e-6) / max(tokens, 1)
        return {
            "name": name,
            "ms": per_token,
            "tokens_per_s": 1e3 / per_token,
            "bound_tokens_per_s": bound,
            "of_bound": 1e3 / per_token / bound,
            "decode": other,
        }
    except Exception as err:  # reported in the table, never replaced by a number
        return {
            "name": name,
            "ms": float("nan"),
            "decode": other,
            "error": f"{type(err).__name__}: {err}"[:200],
        }
    finally:
        core.cfg = preset_cfg


def _fused_render_row(render_step, cfg, dev, repeats, pairs, batch, n_gauss) -> dict:
    """The same render step with ``render.fused`` (torch.compile: Triton on CUDA), last so that a compile
    failure on a new machine costs this row only; the row then carries the error instead of a time."""
    name = f"render loss fwd+bwd, render.fused (batch {batch}, {n_gauss} Gaussians)"
    plain = cfg.render
    cfg.render = replace(plain, fused=True)
    try:
        start = time.perf_counter()
        render_step()  # compiles
        compile_s = time.perf_counter() - start
        ms = time_ms(render_step, repeats, device=dev).median_ms
        return {
            "name": name,
            "ms": ms,
            "ray_gaussian_pairs_per_s": pairs / (ms / 1e3),
            "peak_mb": peak_memory_mb(render_step, dev),
            "compile_s": compile_s,
        }
    except Exception as err:  # reported in the table, never replaced by a number
        return {"name": name, "ms": float("nan"), "error": f"{type(err).__name__}: {err}"[:200]}
    finally:
        cfg.render = plain


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float16", "float32"])
    parser.add_argument("--preset", default="paper", choices=["paper", "tiny"])
    parser.add_argument("--cot_tokens", type=int, default=80)
    parser.add_argument("--batch", type=int, default=PAPER_BATCH)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default="outputs/bench_gpu.json")
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit(
            "--device=cuda but no CUDA device is visible; run on a GPU machine or pass --device=cpu"
        )
    rows = run(args.device, args.dtype, args.preset, args.cot_tokens, args.batch, args.repeats)
    name = torch.cuda.get_device_name(args.device) if args.device.startswith("cuda") else "cpu"
    print(f"device: {name}; torch {torch.__version__}; preset {args.preset} in {args.dtype}")
    print(format_table(rows))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"device": name, "rows": rows}, indent=2, default=str) + "\n")
    return rows


if __name__ == "__main__":
    main()
