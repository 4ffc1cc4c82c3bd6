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


def resolve_device(name: str | torch.device) -> torch.device:
    """Map ``auto|cpu|cuda[:i]`` to a torch device: ``auto`` picks CUDA when present, ``cuda`` the
    current CUDA device. Asking for CUDA where there is none, or for a device index that does not
    exist, is a ConfigError (one line), never a silent CPU run."""
    from fite.errors import ConfigError

    text = str(name).strip().lower()
    if text == "auto":
        return torch.device("cuda", torch.cuda.current_device()) if torch.cuda.is_available() \
            else torch.device("cpu")
    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"--device {name!r}: expected auto, cpu, cuda or cuda:<index>")
    if dev.type == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise ConfigError(f"--device {name}: no CUDA device is available (torch {torch.__version__}, "
                          f"{build}); use --device cpu, or auto to take a GPU when there is one")
    count = torch.cuda.device_count()
    if dev.index is not None and dev.index >= count:
        raise ConfigError(f"--device {name}: this machine has {count} CUDA device(s), cuda:0..cuda:{count - 1}")
    return torch.device("cuda", torch.cuda.current_device() if dev.index is None else dev.index)


def rank_device(device: torch.device, local_rank: int | None) -> torch.device:
    """The device of one rank of a multi-GPU run: ``cuda:<local rank>`` (made current) when the run is on
    CUDA, else ``device``."""
    if device.type != "cuda" or local_rank is None:
        return device
    dev = torch.device("cuda", local_rank)
    torch.cuda.set_device(dev)
    return dev


def device_of(args) -> torch.device:
    """The device a command's parsed arguments name (``--device``; ``auto`` where they have none)."""
    return resolve_device(getattr(args, "device", "auto"))
