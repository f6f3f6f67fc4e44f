"""GST-VLA benchmarks: one table (and a JSON file) over every component.

Each section module exposes ``run(quick) -> list[dict]``; a row has at least ``name`` and ``ms`` and
may carry ``flops`` (then the achieved GFLOP/s and its fraction of this machine's measured matmul
peak are shown), ``peak_rss_mb`` and section-specific columns (tokens/s, speed-ups, ...).

    gstvla-bench [--sections gst reasoning expert latency policies confidence train] [--quick] [--out bench.json]
    python -m lerobot_gstvla.bench [...]            # the same
    python -m lerobot_gstvla.bench.<section> [--quick] [--out ...]   # one section
"""

from __future__ import annotations

import argparse
import importlib
import json
import platform
import sys
from pathlib import Path

import torch

from lerobot_gstvla.analysis.tables import format_table
from lerobot_gstvla.bench.timing import matmul_peak_gflops

SECTIONS = {
    "gst": "lerobot_gstvla.bench.perception",
    "reasoning": "lerobot_gstvla.bench.generation",
    "expert": "lerobot_gstvla.bench.expert",
    "latency": "lerobot_gstvla.bench.latency",
    "policies": "lerobot_gstvla.bench.policies",
    "confidence": "lerobot_gstvla.bench.confidence_cost",
    "train": "lerobot_gstvla.bench.train",
    "remote": "lerobot_gstvla.bench.remote",
}


def main(argv: list[str] | None = None, columns: dict[str, str] | None = None) -> None:
    """Runs the sections and prints one table (``columns``: see ``format_table``)."""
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
    print(format_table(rows, peak, columns))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"machine": machine, "rows": rows}, indent=2))
        print(f"wrote {args.out}")


def section_main(section: str, columns: dict[str, str] | None = None) -> None:
    """``python -m lerobot_gstvla.bench.<section> [--quick] [--out ...]``: the driver on one section."""
    main(["--sections", section, *sys.argv[1:]], columns)


if __name__ == "__main__":
    main()
