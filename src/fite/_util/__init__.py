"""Helpers shared across stages: atomic writes, safe npz I/O, shape checks, hashing, optional imports."""

from __future__ import annotations

from fite._util.checks import check_finite, check_shape
from fite._util.deps import require
from fite._util.io import atomic_write, load_npz, save_npz

__all__ = ["atomic_write", "save_npz", "load_npz", "check_shape", "check_finite", "require"]
