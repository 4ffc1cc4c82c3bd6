"""Evaluation: Poisson meshes of point sets and the paper-protocol metrics (method §5).

``poisson`` and ``metrics`` are leaves (they import only ``fite._util``, ``fite.errors`` and
``fite.data.sampling``), so every stage may measure itself with them, as ``viz`` may draw for any stage.
"""

from __future__ import annotations

from fite.eval.metrics import (
    MAX_DIST_FRAC,
    PaperMetrics,
    PointMetrics,
    fast_chamfer,
    paper_metrics,
    paper_metrics_points,
    point_metrics,
)
from fite.eval.poisson import PoissonSettings, closed_poisson_mesh, poisson_mesh

__all__ = [
    "PoissonSettings",
    "poisson_mesh",
    "closed_poisson_mesh",
    "PaperMetrics",
    "PointMetrics",
    "paper_metrics",
    "paper_metrics_points",
    "point_metrics",
    "fast_chamfer",
    "MAX_DIST_FRAC",
]
