"""Benchmark rows for the Gaussian Spatial Tokenizer and the depth renderer at paper sizes.

Paper sizes: 16 x 16 patches of width 1152 (SigLIP So400m/14 at 224 px), d_g = 768, N_g = 128,
256 Gaussians rendered against a 224 x 224 depth map. The render rows run the plain chunked path
and ``render.fused`` (the compiled hand-derived backward) side by side, with ray-Gaussian pairs per
second. Each row is measured in a fresh subprocess so its peak resident memory (``ru_maxrss``) is its own. FLOPs are counted by torch's FlopCounterMode
(matrix products only; elementwise work is not counted, so the fraction of peak is a lower bound).

    python -m lerobot_gstvla.bench.perception [--quick]
"""

from __future__ import annotations

import multiprocessing as mp
import resource
import time
from dataclasses import replace

import torch
from torch.utils.flop_counter import FlopCounterMode

from lerobot_gstvla.bench.cli import section_main
from lerobot_gstvla.bench.timing import time_ms
from lerobot_gstvla.model.config import GSTConfig, RenderConfig
from lerobot_gstvla.model.gst import GaussianSpatialTokenizer
from lerobot_gstvla.model.render import depth_render_loss

PAPER_GRID, PAPER_PATCH, PAPER_C, IMAGE = (16, 16), 14, 1152, 224


def _inputs(batch: int):
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(batch, PAPER_GRID[0] * PAPER_GRID[1], PAPER_C, generator=g)
    depth = 0.5 + 1.5 * torch.rand(batch, 1, IMAGE, IMAGE, generator=g)
    K = torch.tensor([[282.16, 0, 112.0], [0, 282.16, 112.0], [0, 0, 1]]).expand(batch, 3, 3)
    return feats, depth, K


def _timed(fn, repeats: int) -> tuple[float, float]:
    """Median milliseconds over ``repeats`` calls after one warm-up that counts the FLOPs of one call."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return time_ms(fn, repeats, warmup=0).median_ms, float(counter.get_total_flops())


def _gst_forward(batch: int, repeats: int) -> dict:
    torch.manual_seed(0)
    gst = GaussianSpatialTokenizer(GSTConfig(), PAPER_C, PAPER_GRID, PAPER_PATCH).eval()
    feats, depth, K = _inputs(batch)
    with torch.no_grad():
        ms, flops = _timed(lambda: gst(feats, depth, K), repeats)
    return {"name": f"GST forward, batch {batch}", "ms": ms, "flops": flops}


def _render_loss(batch: int, num_rays: int | None, repeats: int, fused: bool = False) -> dict:
    torch.manual_seed(0)
    gst = GaussianSpatialTokenizer(GSTConfig(), PAPER_C, PAPER_GRID, PAPER_PATCH)
    feats, depth, K = _inputs(batch)
    with torch.no_grad():
        field = gst(feats, depth, K).field
    leaves = [t.detach().clone().requires_grad_(True) for t in field[:3]]
    cfg = replace(RenderConfig(), num_rays=num_rays, fused=fused)

    def step():
        loss, _ = depth_render_loss(type(field)(*leaves, field.valid), depth, K, cfg)
        loss.backward()

    extra = {}
    if fused:  # the first call compiles (not timed); the kernels are elementwise, FLOPs are not counted
        start = time.perf_counter()
        step()
        extra["compile_s"] = time.perf_counter() - start
        ms, flops = time_ms(step, repeats, warmup=0).median_ms, 0.0
    else:
        ms, flops = _timed(step, repeats)
    rays = IMAGE * IMAGE if num_rays is None else num_rays
    label = "all 224x224 rays" if num_rays is None else f"{num_rays} rays/image"
    path = "fused (render.fused)" if fused else "plain"
    name = f"render loss fwd+bwd, {path}, batch {batch}, {label}"
    pairs = batch * rays * field.means.shape[1] / (ms / 1e3)  # ray-Gaussian pairs per second
    return {"name": name, "ms": ms, "flops": flops, "Mpairs_per_s": pairs / 1e6, **extra}


def _child(queue, fn, args):
    torch.set_num_threads(torch.get_num_threads())
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    row = fn(*args)
    row["peak_rss_mb"] = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024
    queue.put(row)


def _isolated(fn, *args) -> dict:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(queue, fn, args))
    proc.start()
    row = queue.get()
    proc.join()
    return row


def run(quick: bool = False) -> list[dict]:
    repeats = 1 if quick else 3
    rows = [_isolated(_gst_forward, 1, repeats * 3), _isolated(_gst_forward, 8, repeats)]
    for fused in (False, True):  # side by side in one run
        rows.append(_isolated(_render_loss, 1, None, repeats, fused))
        if not quick:
            rows.append(_isolated(_render_loss, 8, None, 1, fused))
        rows.append(_isolated(_render_loss, 8, 4096, repeats, fused))
    for r in rows:
        r["section"] = "gst"
    return rows


if __name__ == "__main__":
    section_main("gst")
