"""Stage 0, diffused skinning (method §2): the grid solve and ``SkinningField`` (query, save, load)."""

from __future__ import annotations

from fite.skinning.config import SkinningConfig
from fite.skinning.field import SkinningField
from fite.skinning.io import load_skinning_field, read_field_header, save_skinning_field
from fite.skinning.solver import SkinningResult, SolveStats, solve_skinning_field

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
