"""Helpers shared across stages: atomic writes, safe npz I/O, shape checks, hashing, optional imports."""

from __future__ import annotations

from fite._util.lazy import lazy_exports

_LAZY = {
    "check_finite": "fite._util.checks",
    "check_shape": "fite._util.checks",
    "require": "fite._util.deps",
    "atomic_write": "fite._util.io",
    "load_npz": "fite._util.io",
    "save_npz": "fite._util.io",
}
"""Exported name -> the module that defines it, imported on first use (``fite._util.lazy``)."""

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

__all__ = ["atomic_write", "save_npz", "load_npz", "check_shape", "check_finite", "require"]
