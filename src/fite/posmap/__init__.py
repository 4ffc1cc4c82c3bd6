"""Posmaps (stage 2, method §4.1, §4.3): four orthographic views of a subject's canonical template,
rasterised once per subject; each pose's posmap is a gather of the posed template vertices."""

from __future__ import annotations

from fite.posmap.gather import (
    PosmapTemplate,
    gather_posmaps,
    repose_template,
    template_posed_vertices,
    unpose_template,
)
from fite.posmap.raster import PosmapRaster, rasterize_template, rasterize_template_reference
from fite.posmap.views import (
    FRAME_MARGIN,
    PUBLISHED_VIEWS,
    PosmapFraming,
    PosmapView,
    frame_template,
    ndc_to_pixels,
    project_points,
    published_framing,
    view_matrices,
)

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
