"""fite: FITE clothed-human avatars from posed scans (ECCV 2022), on CPU or GPU, with an open body model."""

from __future__ import annotations

from fite._util.lazy import lazy_exports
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

_LAZY = {
    "load_run": "fite.api",
    "load_body": "fite.api",
    "Run": "fite.api",
    "Animation": "fite.api",
    "Subject": "fite.api",
}
"""The Python API (``fite.api``), imported on first use so ``import fite`` stays light."""

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

__all__ = [
    "__version__",
    "load_run",
    "load_body",
    "Run",
    "Animation",
    "Subject",
    "FiteError",
    "DataError",
    "ShapeError",
    "ConfigError",
    "BodyModelError",
    "MeshError",
    "NonFiniteError",
    "MissingDependencyError",
]
