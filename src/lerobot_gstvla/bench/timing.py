"""The one clock of the benchmarks: warm-up calls, timed repeats, CUDA synchronisation, and the two
machine references the tables compare against (matmul peak, memory bandwidth)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Timing:
    """Wall milliseconds of the timed calls (warm-ups excluded) and the last call's return value."""

    times_ms: tuple[float, ...]
    result: object = None

    @property
    def median_ms(self) -> float:
        return statistics.median(self.times_ms)

    @property
    def min_ms(self) -> float:
        return min(self.times_ms)


def sync(device: torch.device | str | None) -> None:
    """Wait for the work queued on a CUDA ``device``; nothing for the CPU or ``None``."""
    if device is not None and torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def time_ms(
    fn: Callable[[], object], repeats: int, *, warmup: int = 1, device: torch.device | str | None = None
) -> Timing:
    """``warmup`` untimed calls of ``fn()``, then ``repeats`` timed ones; with a CUDA ``device``, its
    queued work is waited for before every clock read."""
    for _ in range(warmup):
        fn()
    times, result = [], None
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        result = fn()
        sync(device)
        times.append(1e3 * (time.perf_counter() - t0))
    return Timing(tuple(times), result)


def matmul_peak_gflops(n: int = 2048, repeats: int = 5) -> float:
    """This machine's achieved float32 CPU peak: the best of ``repeats`` n x n matrix products."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2 * n**3 / (time_ms(lambda: a @ b, repeats).min_ms / 1e3) / 1e9


def memory_bandwidth_gbs(device: torch.device | str, mb: int = 1024, repeats: int = 5) -> float:
    """Achieved bytes per second of a large copy (read + write) on the device, in GB/s."""
    a = torch.empty(mb * 2**20 // 4, dtype=torch.float32, device=device)
    b = torch.empty_like(a)
    ms = time_ms(lambda: b.copy_(a), repeats, device=device).median_ms
    return 2 * a.numel() * 4 / (ms / 1e3) / 1e9


def peak_memory_mb(fn: Callable[[], object], device: torch.device | str) -> float | None:
    """Peak CUDA memory allocated during one call of ``fn()`` in MiB; ``None`` (after the call) elsewhere."""
    if torch.device(device).type != "cuda":
        fn()
        return None
    torch.cuda.reset_peak_memory_stats(device)
    fn()
    sync(device)
    return torch.cuda.max_memory_allocated(device) / 2**20
