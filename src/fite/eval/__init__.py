"""Evaluation: the paper-protocol metrics (method §5); Poisson meshing lives in ``fite.geometry``.

``metrics`` is a leaf (it imports only ``fite._util``, ``fite.errors`` and ``fite.geometry``), so every
stage may measure itself with it, as ``viz`` may draw for any stage.
"""

from __future__ import annotations

from fite._util.lazy import lazy_exports

_LAZY = {
    "MAX_DIST_FRAC": "fite.eval.metrics",
    "MeasureCache": "fite.eval.measure_cache",
    "measure_key": "fite.eval.measure_cache",
    "PaperMetrics": "fite.eval.metrics",
    "PointMetrics": "fite.eval.metrics",
    "fast_chamfer": "fite.eval.metrics",
    "paper_metrics": "fite.eval.metrics",
    "paper_metrics_points": "fite.eval.metrics",
    "point_metrics": "fite.eval.metrics",
}
"""Exported name -> the module that defines it, imported on first use (``fite._util.lazy``)."""

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

__all__ = [
    "MeasureCache",
    "measure_key",
    "PaperMetrics",
    "PointMetrics",
    "paper_metrics",
    "paper_metrics_points",
    "point_metrics",
    "fast_chamfer",
    "MAX_DIST_FRAC",
]
