"""Stage 0, diffused skinning (method §2): the grid solve and ``SkinningField`` (query, save, load)."""

from __future__ import annotations

from fite._util.lazy import lazy_exports

_LAZY = {
    "SkinningConfig": "fite.skinning.config",
    "SkinningField": "fite.skinning.field",
    "load_skinning_field": "fite.skinning.io",
    "read_field_header": "fite.skinning.io",
    "save_skinning_field": "fite.skinning.io",
    "SkinningResult": "fite.skinning.solver",
    "SolveStats": "fite.skinning.solver",
    "solve_skinning_field": "fite.skinning.solver",
}
"""Exported name -> the module that defines it, imported on first use (``fite._util.lazy``)."""

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

__all__ = [
    "SkinningConfig",
    "SkinningResult",
    "SolveStats",
    "SkinningField",
    "solve_skinning_field",
    "save_skinning_field",
    "load_skinning_field",
    "read_field_header",
]
