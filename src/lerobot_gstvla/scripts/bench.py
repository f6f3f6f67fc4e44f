"""GST-VLA benchmarks: one table (and a JSON file) over every component.

Each section module exposes ``run(quick) -> list[dict]``; a row has at least ``name`` and ``ms`` and
may carry ``flops`` (then the achieved GFLOP/s and its fraction of this machine's measured matmul
peak are shown), ``peak_rss_mb`` and section-specific columns (tokens/s, speed-ups, ...).

    gstvla-bench [--sections gst reasoning expert latency] [--quick] [--out bench.json]
"""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import time
from pathlib import Path

import torch

SECTIONS = {
    "gst": "lerobot_gstvla.scripts.bench_gst",
    "reasoning": "lerobot_gstvla.scripts.bench_reasoning",
    "expert": "lerobot_gstvla.scripts.bench_expert",
    "latency": "lerobot_gstvla.scripts.bench_latency",
}


def matmul_peak_gflops(n: int = 2048, repeats: int = 5) -> float:
    """This machine's achieved float32 peak: the best of ``repeats`` n x n matrix products."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def format_table(rows: list[dict], peak: float) -> str:
    fixed = ["section", "name", "ms", "GFLOP/s", "% peak", "peak_rss_mb"]
    extra = sorted({k for r in rows for k in r} - set(fixed) - {"flops"})
    header = fixed + extra
    lines = []
    for r in rows:
        cells = dict(r)
        if r.get("flops"):
            gflops = r["flops"] / (r["ms"] / 1e3) / 1e9
            cells["GFLOP/s"], cells["% peak"] = gflops, 100 * gflops / peak
        lines.append([_fmt(cells.get(k, "")) for k in header])
    widths = [max(len(h), *(len(line[i]) for line in lines)) for i, h in enumerate(header)]
    out = [" | ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))]
    out.append("-|-".join("-" * w for w in widths))
    out += [" | ".join(c.ljust(w) for c, w in zip(line, widths, strict=True)) for line in lines]
    return "\n".join(out)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.1f}" if abs(v) >= 10 else f"{v:.3g}"
    return str(v)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="GST-VLA benchmarks")
    parser.add_argument("--sections", nargs="+", default=list(SECTIONS), choices=list(SECTIONS))
    parser.add_argument("--quick", action="store_true", help="fewer repeats and sizes (smoke run)")
    parser.add_argument("--out", type=Path, default=None, help="write the rows and machine facts as JSON")
    args = parser.parse_args(argv)

    peak = matmul_peak_gflops()
    machine = {
        "cpu": platform.processor() or platform.machine(),
        "threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "torch": torch.__version__,
        "matmul_peak_gflops": peak,
    }
    print(f"machine: {machine}")
    rows = []
    for name in args.sections:
        print(f"running section {name} ...", flush=True)
        rows += importlib.import_module(SECTIONS[name]).run(args.quick)
    print(format_table(rows, peak))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"machine": machine, "rows": rows}, indent=2))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
