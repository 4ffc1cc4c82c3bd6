"""fite: FITE clothed-human avatars from posed scans (ECCV 2022), on CPU or GPU, with an open body model."""

from __future__ import annotations

from fite.errors import (
    BodyModelError,
    ConfigError,
    DataError,
    FiteError,
    MeshError,
    MissingDependencyError,
    NonFiniteError,
    ShapeError,
)

__version__ = "0.1.0"

__all__ = [
    "__version__",
    "FiteError",
    "DataError",
    "ShapeError",
    "ConfigError",
    "BodyModelError",
    "MeshError",
    "NonFiniteError",
    "MissingDependencyError",
]
