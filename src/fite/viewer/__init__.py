"""The browser viewer of ``fite view`` (viser): scenes of plain arrays, the server and its controls,
and the loaders of runs, subjects and PLY folders (:mod:`fite.viewer.sources`, torch; not imported here)."""

from __future__ import annotations

from fite.viewer.app import ViewerApp
from fite.viewer.scene import (
    COLOR_MODES,
    CameraPose,
    MeshTrack,
    ViewerScene,
    frame_camera,
    frame_colors,
)

__all__ = ["ViewerApp", "ViewerScene", "MeshTrack", "CameraPose", "COLOR_MODES", "frame_colors", "frame_camera"]
