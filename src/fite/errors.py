"""Errors a user can cause. Each message names the file, the field, what was expected and what was found."""

from __future__ import annotations


class FiteError(Exception):
    """Base of every error caused by user input; the CLI prints it on one line and exits 2."""


class DataError(FiteError):
    """A data file is missing, unreadable or inconsistent."""


class ShapeError(FiteError):
    """An array has the wrong shape or dtype."""


class ConfigError(FiteError):
    """A configuration value or key is invalid."""


class BodyModelError(FiteError):
    """A body model file or body description is invalid."""


class MeshError(FiteError):
    """A mesh is unsuitable (open where a closed one is needed, degenerate, ...)."""


class NonFiniteError(FiteError):
    """An array holds NaN or Inf."""


class MissingDependencyError(FiteError):
    """An optional package needed for a feature is not installed."""
