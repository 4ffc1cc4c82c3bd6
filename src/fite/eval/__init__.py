"""Evaluation: the paper-protocol metrics (method §5); Poisson meshing lives in ``fite.geometry``.

``metrics`` is a leaf (it imports only ``fite._util``, ``fite.errors`` and ``fite.geometry``), so every
stage may measure itself with it, as ``viz`` may draw for any stage.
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

__all__ = [
    "PaperMetrics",
    "PointMetrics",
    "paper_metrics",
    "paper_metrics_points",
    "point_metrics",
    "fast_chamfer",
    "MAX_DIST_FRAC",
]
