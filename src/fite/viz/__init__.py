"""Pictures without OpenGL: orthographic views, numba rasterisation, shaded meshes and point clouds,
error colours, contact sheets, PNG and GIF files. Draws plain arrays; imports only fite.geometry and fite._util.
"""

from __future__ import annotations

from fite.viz.camera import NAMED_VIEWS, Framing, View, frame_views, parse_views, project
from fite.viz.image import contact_sheet, save_gif, save_png
from fite.viz.render import error_colors, rasterize, render_mesh, render_points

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
