"""Process-wide switches, set once by the CLI and the benchmarks (never by library code)."""

from __future__ import annotations

import torch


def setup(*, num_threads: int | None = None) -> None:
    """Flush denormals (5x faster softplus MLPs on CPU) and optionally fix the thread count."""
    torch.set_flush_denormal(True)
    if num_threads is not None:
        set_threads(num_threads)


def set_threads(num_threads: int) -> None:
    """Fix torch's and numba's thread counts together. numba's OpenMP layer sets the process's OpenMP
    thread count to its own at each parallel kernel (e.g. the posmap rasteriser), and torch's CPU
    intra-op pool shares that setting: with only torch's set, ``--threads 1`` silently became 2 after
    the first such kernel (and runs that must be bitwise reproducible were not)."""
    import numba

    torch.set_num_threads(num_threads)
    numba.set_num_threads(min(num_threads, numba.config.NUMBA_NUM_THREADS))


def resolve_device(name: str) -> torch.device:
    """Map ``auto|cpu|cuda[:i]`` to a torch device; ``auto`` picks CUDA when available."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)
