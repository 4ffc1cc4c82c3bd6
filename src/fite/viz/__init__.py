"""Pictures without OpenGL: orthographic views, numba rasterisation, shaded meshes and point clouds,
error colours, contact sheets, PNG and GIF files. Draws plain arrays; imports only fite.geometry and fite._util.
"""

from __future__ import annotations

from fite._util.lazy import lazy_exports

_LAZY = {
    "NAMED_VIEWS": "fite.viz.camera",
    "Framing": "fite.viz.camera",
    "View": "fite.viz.camera",
    "frame_views": "fite.viz.camera",
    "parse_views": "fite.viz.camera",
    "project": "fite.viz.camera",
    "contact_sheet": "fite.viz.image",
    "save_gif": "fite.viz.image",
    "save_png": "fite.viz.image",
    "error_colors": "fite.viz.render",
    "rasterize": "fite.viz.render",
    "render_mesh": "fite.viz.render",
    "render_points": "fite.viz.render",
}
"""Exported name -> the module that defines it, imported on first use (``fite._util.lazy``)."""

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

__all__ = [
    "NAMED_VIEWS",
    "View",
    "Framing",
    "frame_views",
    "parse_views",
    "project",
    "rasterize",
    "render_mesh",
    "render_points",
    "error_colors",
    "contact_sheet",
    "save_png",
    "save_gif",
]
