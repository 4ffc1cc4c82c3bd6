"""Timing helpers for the benchmarks: warm-up, median of repeats, one line per case."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch

HEADER = f"{'stage':<10} {'case':<28} {'size':<18} {'device':<6} {'median_ms':>10} {'items_per_s':>12} {'ratio_vs_naive':>15}"


def time_median(fn: Callable[[], object], *, repeats: int = 5, warmup: int = 1) -> float:
    """Median wall time in seconds of ``fn`` over ``repeats`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def row(stage: str, case: str, size: str, device: str, seconds: float, items: float,
        naive_seconds: float | None | str) -> str:
    """One table line; ``naive_seconds`` None marks the naive case itself, "-" a case without one."""
    if isinstance(naive_seconds, str):
        ratio = naive_seconds
    else:
        ratio = f"{naive_seconds / seconds:.1f}x" if naive_seconds else "1.0x (naive)"
    return (f"{stage:<10} {case:<28} {size:<18} {device:<6} {seconds * 1e3:>10.2f} "
            f"{items / seconds:>12.1f} {ratio:>15}")


def print_header() -> None:
    from fite.machine import machine_line

    print(f"# {machine_line()}")
    print(f"# torch {torch.__version__}, threads={torch.get_num_threads()}")
    print(HEADER)
