"""Posmaps (stage 2, method §4.1, §4.3): four orthographic views of a subject's canonical template,
rasterised once per subject; each pose's posmap is a gather of the posed template vertices."""

from __future__ import annotations

from fite._util.lazy import lazy_exports

_LAZY = {
    "PosmapTemplate": "fite.posmap.gather",
    "gather_posmaps": "fite.posmap.gather",
    "repose_template": "fite.posmap.gather",
    "template_posed_vertices": "fite.posmap.gather",
    "unpose_template": "fite.posmap.gather",
    "PosmapRaster": "fite.posmap.raster",
    "rasterize_template": "fite.posmap.raster",
    "rasterize_template_reference": "fite.posmap.raster",
    "FRAME_MARGIN": "fite.posmap.views",
    "PUBLISHED_VIEWS": "fite.posmap.views",
    "PosmapFraming": "fite.posmap.views",
    "PosmapView": "fite.posmap.views",
    "frame_template": "fite.posmap.views",
    "ndc_to_pixels": "fite.posmap.views",
    "project_points": "fite.posmap.views",
    "published_framing": "fite.posmap.views",
    "view_matrices": "fite.posmap.views",
}
"""Exported name -> the module that defines it, imported on first use (``fite._util.lazy``)."""

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

__all__ = [
    "PosmapView",
    "PUBLISHED_VIEWS",
    "PosmapFraming",
    "FRAME_MARGIN",
    "frame_template",
    "published_framing",
    "view_matrices",
    "project_points",
    "ndc_to_pixels",
    "PosmapRaster",
    "rasterize_template",
    "rasterize_template_reference",
    "unpose_template",
    "repose_template",
    "template_posed_vertices",
    "gather_posmaps",
    "PosmapTemplate",
]
