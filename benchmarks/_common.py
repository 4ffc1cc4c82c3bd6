"""Helpers of the benchmarks: timing (warm-up, median of repeats, one line per case) and the shared data."""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
"""The checkout."""
SHARED_DATA = ROOT.parent / "shared" / "data"
"""The shared data (CMU BVH files, MakeHuman clothes) beside the checkout, where the tests look too."""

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


def add_data_argument(p: argparse.ArgumentParser) -> None:
    """``--data DIR``: the shared data folder (default: ``shared/data`` beside the checkout)."""
    p.add_argument("--data", type=Path, default=SHARED_DATA,
                   help=f"shared data folder with mocap/ and makehuman/ (default {SHARED_DATA})")
