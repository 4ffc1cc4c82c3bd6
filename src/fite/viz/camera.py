"""Orthographic views of the canonical frame and a shared framing for the pictures of a sheet.

Canonical frame: Y up, +Z the body's front, +X the body's left, metres. A
:class:`View` turns the world into view coordinates: x to the right of the picture, y up, z towards
the camera. Azimuth 0 looks at the body's front (camera on +Z looking towards −Z), 90 from the
body's left side (camera on +X), 180 from behind. A :class:`Framing` maps view coordinates to
pixels; :func:`frame_views` fits one framing to every item and view of a sheet, so that the frames
of a motion share a scale and a centre. Pixel (row i, column j) has its centre at continuous image
coordinates (j + 0.5, i + 0.5), row 0 at the top.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fite.errors import ConfigError, ShapeError
from fite.geometry.raster import as_size

DEFAULT_MARGIN = 0.05  # fraction of the picture left empty on every side
MIN_EXTENT = 1e-6  # metres; a framing of a single point still gets a finite scale

# Named views: azimuth and elevation in degrees.
NAMED_VIEWS: dict[str, tuple[float, float]] = {
    "front": (0.0, 0.0),
    "back": (180.0, 0.0),
    "left": (90.0, 0.0),
    "side": (90.0, 0.0),
    "right": (-90.0, 0.0),
    "three_quarter": (45.0, 0.0),
    "3/4": (45.0, 0.0),
    "top": (0.0, 90.0),
}


@dataclass(frozen=True)
class View:
    """An orthographic view direction.

    Attributes:
        azimuth_deg: rotation of the camera about +Y; 0 = camera on +Z looking at the body's front,
            90 = camera on +X (the body's left side), 180 = from behind.
        elevation_deg: camera height angle; positive looks down from above.
        roll_deg: rotation of the picture content about the viewing axis, counter-clockwise.
        name: a label for sheets (e.g. ``"front"``).
    """

    azimuth_deg: float = 0.0
    elevation_deg: float = 0.0
    roll_deg: float = 0.0
    name: str = ""

    @classmethod
    def named(cls, name: str) -> View:
        """A view by name (front, back, left, side, right, three_quarter, 3/4, top) or azimuth degrees.

        Raises:
            ConfigError: for an unknown name.
        """
        key = name.strip().lower()
        if key in NAMED_VIEWS:
            az, el = NAMED_VIEWS[key]
            return cls(az, el, 0.0, key)
        try:
            return cls(float(key), 0.0, 0.0, f"az{float(key):g}")
        except ValueError:
            raise ConfigError(
                f"view {name!r} is unknown; expected one of {', '.join(NAMED_VIEWS)} or an azimuth in degrees"
            ) from None

    def rotation(self) -> np.ndarray:
        """(3, 3) float64 world-to-view rotation; rows are the view's right, up and back axes."""
        az, el, roll = (math.radians(a) for a in (self.azimuth_deg, self.elevation_deg, self.roll_deg))
        back = np.array([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])
        right = np.array([math.cos(az), 0.0, -math.sin(az)])
        up = np.cross(back, right)
        c, s = math.cos(roll), math.sin(roll)
        return np.stack([c * right - s * up, s * right + c * up, back])

    def to_view(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) world points → (..., 3) view coordinates (x right, y up, z towards the camera)."""
        return np.asarray(points, dtype=np.float64) @ self.rotation().T


def parse_views(text: str) -> list[View]:
    """Comma-separated view names (``"front,side"``) → views; see :meth:`View.named`."""
    names = [t for t in text.split(",") if t.strip()]
    if not names:
        raise ConfigError(f"views {text!r}: expected at least one view name")
    return [View.named(t) for t in names]


@dataclass(frozen=True)
class Framing:
    """World → pixel mapping shared by the pictures of a sheet.

    Attributes:
        center: (3,) float64 world point drawn at the centre of every picture, metres.
        pixels_per_metre: scale at the framing's picture size.
    """

    center: np.ndarray
    pixels_per_metre: float

    def scaled(self, factor: float) -> Framing:
        """The same framing for a picture ``factor`` times larger (supersampling)."""
        return Framing(self.center, self.pixels_per_metre * factor)


def _check_points(name: str, p) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ShapeError(f"field {name!r} has shape {p.shape}; expected (N, 3) float")
    return p


def frame_views(
    points: np.ndarray | Sequence[np.ndarray],
    views: View | Sequence[View],
    size: int | Sequence[int],
    margin: float = DEFAULT_MARGIN,
) -> Framing:
    """Fit one framing so that every item is inside the picture in every view.

    The centre is the middle of the items' joint bounding box (so a walking body moves across
    the frames of a sheet); the scale is the largest one that keeps every point at least
    ``margin`` × size from the picture's border in every view.

    Args:
        points: (N, 3) float array or a sequence of them (one per item), world frame, metres.
        views: one view or several.
        size: picture size, an int or (H, W).
        margin: fraction of the picture left empty on each side, in [0, 0.5).

    Returns:
        The framing, for :func:`project` and the renderers.
    """
    items = [points] if isinstance(points, np.ndarray) and points.ndim == 2 else list(points)
    items = [_check_points(f"points[{i}]", p) for i, p in enumerate(items)]
    items = [p for p in items if len(p)]
    views = [views] if isinstance(views, View) else list(views)
    if not items or not views:
        return Framing(np.zeros(3), 1.0)
    if not 0.0 <= margin < 0.5:
        raise ConfigError(f"framing margin {margin}: expected a value in [0, 0.5)")
    H, W = as_size(size)
    lo = np.min([p.min(0) for p in items], axis=0)
    hi = np.max([p.max(0) for p in items], axis=0)
    center = 0.5 * (lo + hi)
    scale = math.inf
    for view in views:
        R = view.rotation()
        half = np.max([np.abs((p - center) @ R[:2].T).max(0) for p in items], axis=0)  # (2,)
        half = np.maximum(half, MIN_EXTENT)
        scale = min(scale, (1 - 2 * margin) * W / (2 * half[0]), (1 - 2 * margin) * H / (2 * half[1]))
    return Framing(center, float(scale))


def project(points: np.ndarray, view: View, framing: Framing, size: int | Sequence[int]) -> np.ndarray:
    """World points → continuous pixel coordinates and depth.

    Args:
        points: (N, 3) float world points, metres.
        view: the view.
        framing: the world → pixel mapping.
        size: picture size, an int or (H, W).

    Returns:
        (N, 3) float64 columns (u, v, depth): u along the columns and v down the rows (pixel
        centres at +0.5), depth in metres along the viewing direction (larger is farther).
    """
    H, W = as_size(size)
    q = (np.asarray(points, dtype=np.float64) - framing.center) @ view.rotation().T  # (N, 3)
    s = framing.pixels_per_metre
    return np.stack([0.5 * W + s * q[:, 0], 0.5 * H - s * q[:, 1], -q[:, 2]], axis=1)
