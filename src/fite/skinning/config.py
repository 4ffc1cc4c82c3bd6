"""Settings of stage 0, the diffused skinning field (method §2), and its presets.

``SkinningConfig`` holds every setting of the solve; its defaults are the published values.
``PRESETS`` maps each preset name of the shared vocabulary (``fite._util.stage_args.PRESET_NAMES``)
to a complete config: the presets differ only in the grid resolution.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from fite.errors import ConfigError

ESTIMATORS = ("lstsq", "fite")
"""Surface-gradient estimators of the skinning solve (``fite.skinning.surface``)."""

__all__ = ["SkinningConfig", "PRESETS", "preset"]


@dataclass(frozen=True)
class SkinningConfig:
    """Settings of the diffused-skinning solve (method §2)."""

    resolution: int = 256
    """Cells per axis R (published: 2^8 = 256)."""
    leg_angle_deg: float = 15.0
    """Canonical hip spread, degrees (method §1.2)."""
    value_weight: float = 1000.0
    """λ_v, PointInterpolant --valueWeight (default 1000)."""
    gradient_weight: float = 0.05
    """λ_g, PointInterpolant --gradientWeight as FITE sets it."""
    bilaplacian_weight: float = 1.0
    """λ_b, PointInterpolant --biLapWeight (default 1)."""
    gradient_estimator: str = "lstsq"
    """Surface gradients: "lstsq" (least squares, tangential) or "fite" (published, ≈ ½)."""
    area_samples_per_vertex: float = 8.0
    """Area-uniform constraint samples, as a multiple of the vertex count (0: vertices only)."""
    unit_sample_weights: bool = True
    """Every constraint point weighs 1, as every input point does in PointInterpolant (True), or
    the weights sum to the vertex count whatever the number of area samples (False)."""
    coarsest_resolution: int = 16
    """Lowest resolution of the cascade's first level (R is halved while it stays ≥ this)."""
    coarse_direct: bool = True
    """Solve the first level exactly with a sparse LU (else PCG to ``coarse_tolerance``)."""
    coarse_tolerance: float = 1e-5
    """Relative PCG residual at the coarsest level."""
    coarse_max_iterations: int = 3000
    """Iteration cap at the coarsest level."""
    fine_tolerance: float = 1e-3
    """Relative PCG residual at the finer levels."""
    fine_max_iterations: int = 60
    """Iteration cap at each finer level."""
    finest_max_iterations: int = 30
    """Iteration cap at the finest level (the expensive one)."""
    box_margin: float = 0.08
    """Finest level: solve only in the body's bbox grown by this many metres (coarser levels
    double it per level; the rest of the cube keeps the prolonged coarser solution)."""
    chunk_channels: int = 0
    """Channels solved together; 0 picks the largest chunk that fits ``memory_budget_gb``."""
    memory_budget_gb: float = 6.0
    """Working memory allowed for the CG grids of one chunk."""
    empty_eps: float = 1e-6
    """A voxel whose clamped weights sum below this takes its nearest vertex's weights."""
    seed: int = 0
    """Seed of the area samples (held-out check samples use seed + 1)."""
    backend: str = "auto"
    """"numba" (CPU), "torch" (any device) or "auto" (numba on CPU, torch on CUDA)."""

    def validate(self) -> SkinningConfig:
        """Raise ConfigError for inconsistent settings; returns self."""
        if self.resolution < 8 or self.resolution % 8:
            raise ConfigError(f"skinning.resolution {self.resolution}: expected a multiple of 8, at least 8")
        if not 0.0 <= self.leg_angle_deg <= 45.0:
            raise ConfigError(f"skinning.leg_angle_deg {self.leg_angle_deg}: expected 0 to 45 degrees")
        if self.gradient_estimator not in ESTIMATORS:
            raise ConfigError(
                f"gradient estimator {self.gradient_estimator!r} is unknown; expected one of "
                f"{', '.join(ESTIMATORS)}"
            )
        if self.backend not in ("auto", "numba", "torch"):
            raise ConfigError(f"backend {self.backend!r} is unknown; expected auto, numba or torch")
        if self.value_weight <= 0 or self.gradient_weight < 0 or self.bilaplacian_weight <= 0:
            raise ConfigError("skinning weights must be value > 0, gradient ≥ 0, bi-Laplacian > 0")
        return self


def paper() -> SkinningConfig:
    """The published grid: 256³."""
    return SkinningConfig()


def cpu_small() -> SkinningConfig:
    """128³: a few seconds to a minute on 2 cores, surface error still below the published 256³ one's double."""
    return SkinningConfig(resolution=128)


def demo() -> SkinningConfig:
    """``fite demo``: 128³, as ``cpu-small``."""
    return SkinningConfig(resolution=128)


def tiny() -> SkinningConfig:
    """The CI smoke run: 32³."""
    return SkinningConfig(resolution=32)


PRESETS = {"tiny": tiny, "demo": demo, "cpu-small": cpu_small, "paper": paper}


def preset(name: str, **overrides) -> SkinningConfig:
    """The named preset with ``overrides`` replaced, validated; ConfigError for an unknown name."""
    if name not in PRESETS:
        raise ConfigError(f"preset {name!r}: expected one of {', '.join(PRESETS)}")
    return dataclasses.replace(PRESETS[name](), **overrides).validate()
