"""Process-wide switches, set once by the CLI and the benchmarks (never by library code)."""

from __future__ import annotations

import torch


def setup(*, num_threads: int | None = None) -> None:
    """Flush denormals (5x faster softplus MLPs on CPU) and optionally fix torch's thread count."""
    torch.set_flush_denormal(True)
    if num_threads is not None:
        torch.set_num_threads(num_threads)


def resolve_device(name: str) -> torch.device:
    """Map ``auto|cpu|cuda[:i]`` to a torch device; ``auto`` picks CUDA when available."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)
