"""How fast this machine is, in a few seconds: speed factors against a reference machine.

Timings from different machines only compare through a common yardstick. :func:`measure` times three
small workloads that stand for fite's hot paths — float32 matrix products (the MLPs), a numba loop
(the rasteriser and Broyden kernels) and one screened Poisson of a fixed point set (the scanner's
closure and the evaluation meshes) — and divides the reference machine's seconds by this machine's:
a factor of 2 means twice as fast as the reference. The reference is a 2-core AMD EPYC at 2.45 GHz
(AVX2, no AVX-512, AMX or AVX512-BF16), measured idle; the demo's stages ran 0.6–1.0× as fast on the
other CI kind, a 2-core Xeon @ 2.0 GHz without AMX (docs/demo-speed.md).
"""

from __future__ import annotations

import functools
import os
import platform
import time
from dataclasses import dataclass

import numpy as np

__all__ = ["MachineSpeed", "REFERENCE", "measure", "machine_line", "cpu_flags", "cpu_model"]

REFERENCE = {"matmul_s": 0.10, "numba_s": 0.0242, "poisson_s": 0.62}
"""Seconds of each workload on the reference machine (idle, single-threaded; see the module docstring)."""
REFERENCE_NAME = "2-core AMD EPYC @ 2.45 GHz (AVX2)"


def _cpuinfo_field(name: str) -> str | None:
    """The first ``name : value`` line of ``/proc/cpuinfo`` (None where there is none)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.split(":", 1)[0].strip() == name:
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_model() -> str:
    """The CPU's model name (``lscpu``'s), or the platform's processor string."""
    return _cpuinfo_field("model name") or platform.processor() or platform.machine()


def cpu_flags() -> set[str]:
    """The CPU feature flags of ``/proc/cpuinfo`` (empty where there is none)."""
    return set((_cpuinfo_field("flags") or "").split())


@dataclass(frozen=True)
class MachineSpeed:
    """The three workloads' seconds here and their speed factors against :data:`REFERENCE`."""

    model: str
    cores: int
    amx: bool
    avx512_bf16: bool
    matmul_s: float
    numba_s: float
    poisson_s: float

    def factor(self, key: str) -> float:
        """Reference seconds / seconds here for ``matmul``, ``numba`` or ``poisson`` (> 1: faster)."""
        return REFERENCE[f"{key}_s"] / getattr(self, f"{key}_s")

    def line(self) -> str:
        """One line for benchmark tables and reports."""
        flags = f"AMX {'yes' if self.amx else 'no'}, avx512_bf16 {'yes' if self.avx512_bf16 else 'no'}"
        return (f"machine: {self.model}, {self.cores} cores, {flags}; speed vs {REFERENCE_NAME}: "
                f"matmul {self.factor('matmul'):.2f}x, numba {self.factor('numba'):.2f}x, "
                f"Poisson {self.factor('poisson'):.2f}x")

    def as_dict(self) -> dict:
        return {"model": self.model, "cores": self.cores, "amx": self.amx, "avx512_bf16": self.avx512_bf16,
                "seconds": {"matmul": self.matmul_s, "numba": self.numba_s, "poisson": self.poisson_s},
                "factors": {k: round(self.factor(k), 3) for k in ("matmul", "numba", "poisson")},
                "reference": REFERENCE_NAME}


def _best_of(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _matmul_seconds() -> float:
    """One thread, 24 products of 512² float32 matrices (6.4 GFLOP): the MLP layers' kernel."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        g = torch.Generator().manual_seed(0)
        a = torch.randn(512, 512, generator=g)
        b = torch.randn(512, 512, generator=g)

        def work():
            for _ in range(24):
                a @ b
        work()
        work()
        return _best_of(work, 7)
    finally:
        torch.set_num_threads(threads)


def _numba_seconds() -> float:
    """A compiled loop with a data-dependent branch over 20M floats (compilation excluded)."""
    import numba

    @numba.njit(cache=False)
    def kernel(x: np.ndarray) -> float:
        s = 0.0
        for i in range(x.shape[0]):
            v = x[i]
            s += v * v if v > 0.5 else 0.5 * v
        return s

    x = np.random.default_rng(0).random(20_000_000)
    kernel(x[:10])
    return _best_of(lambda: kernel(x), 5)


def _poisson_seconds() -> float:
    """One single-threaded depth-5 screened Poisson of 20k oriented points on a bumpy sphere."""
    from fite.geometry.poisson import PoissonSettings, poisson_mesh

    rng = np.random.default_rng(0)
    n = rng.normal(size=(20_000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    r = 0.5 + 0.05 * np.sin(5 * n[:, 0]) * np.cos(3 * n[:, 1])
    p = n * r[:, None]
    s = PoissonSettings(depth=5, full_depth=4, num_threads=1)
    return _best_of(lambda: poisson_mesh(p, n, s), 2)


def measure() -> MachineSpeed:
    """Time the three workloads (about 2.5 s on the reference machine, numba's compilation included)."""
    flags = cpu_flags()
    return MachineSpeed(model=cpu_model(), cores=os.cpu_count() or 1, amx="amx_tile" in flags,
                        avx512_bf16="avx512_bf16" in flags, matmul_s=_matmul_seconds(),
                        numba_s=_numba_seconds(), poisson_s=_poisson_seconds())


@functools.lru_cache(maxsize=1)
def machine_line() -> str:
    """:meth:`MachineSpeed.line` of this machine, measured once per process."""
    return measure().line()
