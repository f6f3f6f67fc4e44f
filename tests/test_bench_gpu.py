"""The GPU benchmark script runs end to end (here on the CPU with the tiny preset) and reports every row
the GPU run needs; no row's time is asserted."""

import json

from lerobot_gstvla.bench.gpu import main


def test_bench_gpu_reports_latency_decoding_render_and_training_rows(tmp_path):
    out = tmp_path / "bench.json"
    rows = main(
        [
            "--device=cpu",
            "--preset=tiny",
            "--dtype=float32",
            "--batch=2",
            "--repeats=1",
            "--cot_tokens=8",
            f"--out={out}",
        ]
    )
    names = [r["name"] for r in rows]
    assert names[:5] == [
        "latency encode",
        "latency gst",
        "latency cot",
        "latency ode",
        "latency total (timed around the call)",
    ]
    decoding = rows[names.index("DA-CoT decoding")]
    # the bound is the measured bandwidth over the LM's weight bytes (2-block width-128 Qwen2: 2.2 MiB)
    assert abs(decoding["lm_weights_mb"] - 2.24) < 0.05
    bound = decoding["bandwidth_gbs"] * 1e9 / (decoding["lm_weights_mb"] * 2**20)
    assert abs(decoding["bound_tokens_per_s"] - bound) < 1e-3 * bound
    assert decoding["decode"] == "lean"  # the tiny preset's; the other path is timed beside it
    other = rows[names.index("DA-CoT decoding, decode=transformers")]
    assert "error" not in other and other["decode"] == "transformers" and other["tokens_per_s"] > 0
    assert any(n.startswith("render loss fwd+bwd (batch 2, 64 Gaussians)") for n in names)
    fused = rows[names.index("render loss fwd+bwd, render.fused (batch 2, 64 Gaussians)")]
    assert "error" not in fused and fused["compile_s"] > 0
    assert any(n.startswith("training step (batch 2") for n in names)
    assert all(r["ms"] > 0 for r in rows)
    assert json.loads(out.read_text())["device"] == "cpu"
