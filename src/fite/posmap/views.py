"""The four orthographic posmap views, the per-subject framing and the projection of points (method §4.1, §4.3).

A view maps a canonical point p (metres) to normalised device coordinates

    (x_ndc, y_ndc, z') = S · Rx(x_rot) · Ry(y_rot) · s · (p − c),        S = diag(x_stretch, 1, 1)

with Ry, Rx the standard right-handed rotations (method §4.1). The camera looks down −z' from the
+z' side, so the nearest surface has the **largest** z'. Pixel (row r, col c) of an H×W posmap has
its centre at x_ndc = (2c+1)/W − 1, y_ndc = 1 − (2r+1)/H: row 0 is the top (the published
glReadPixels result after its vertical flip). ``grid_sample(..., align_corners=False)`` reads pixel
centres at exactly these coordinates once y is negated, which is what :func:`project_points` returns.

Framing (``c``, ``s``). The published script places SMPL bodies with ``y_ndc = y' + 0.25`` and s = 1;
that assumes SMPL's origin (well above the body's vertical centre). Anny's origin is at the pelvis,
so fite frames each subject from its canonical template instead (:func:`frame_template`): ``c`` is
the centre of the template's axis-aligned bounding box, and ``s`` stays 1 (posmap pixels keep the
published metric size) unless the centred template would leave ``[−margin, margin]²`` in some view,
in which case ``s`` shrinks to fit exactly. Posmap *values* are posed positions in metres and do not
depend on the framing; only which pixel sees which surface point does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from fite._util.checks import check_finite, check_shape
from fite.errors import ShapeError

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
]

FRAME_MARGIN = 0.95  # every template vertex projects inside [−0.95, 0.95]² in every view
PUBLISHED_Y_SHIFT = 0.25  # method §4.1, configs/projection_list.yaml (SMPL placement)


@dataclass(frozen=True)
class PosmapView:
    """One orthographic posmap view (method §4.1, ``configs/projection_list.yaml``).

    Attributes:
        name: the view's key (``rightfront`` …).
        y_rot_deg: rotation about +Y, degrees, applied first.
        x_rot_deg: rotation about +X, degrees, applied second.
        x_stretch: scale of x_ndc after the rotations (1.25 in the published views).
    """

    name: str
    y_rot_deg: float
    x_rot_deg: float
    x_stretch: float = 1.25

    def rotation(self) -> np.ndarray:
        """(3, 3) float64 S · Rx · Ry: rows give x_ndc, y_ndc and z' (towards the camera)."""
        a, b = math.radians(self.y_rot_deg), math.radians(self.x_rot_deg)
        Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        Rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
        return np.diag([self.x_stretch, 1.0, 1.0]) @ Rx @ Ry


PUBLISHED_VIEWS = (
    PosmapView("rightfront", 45.0, 30.0),
    PosmapView("rightback", 135.0, -30.0),
    PosmapView("leftback", 225.0, 30.0),
    PosmapView("leftfront", 315.0, -30.0),
)


@dataclass(frozen=True)
class PosmapFraming:
    """Where a subject sits in its posmaps: ndc = S·Rx·Ry · scale · (p − centre).

    Attributes:
        centre: (3,) float64 canonical point mapped to the middle of every view, metres.
        scale: dimensionless zoom (1 keeps the published metric size: 1 ndc unit = 1 m before
            the x-stretch).
    """

    centre: Tensor
    scale: float

    def validate(self) -> PosmapFraming:
        check_shape("centre", self.centre, "3", where="posmap framing", kind="float")
        check_finite("centre", self.centre, where="posmap framing")
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ShapeError(f"posmap framing: field 'scale' is {self.scale}; expected a positive number")
        return self


def published_framing() -> PosmapFraming:
    """The published SMPL placement (y_ndc = y' + 0.25, scale 1) for views with |x_rot| = 30°.

    A centre (0, −0.25 / cos 30°, 0) shifts y_ndc by +0.25 in each published view; it also shifts
    z' by a constant, which changes no visibility.
    """
    cy = -PUBLISHED_Y_SHIFT / math.cos(math.radians(30.0))
    return PosmapFraming(torch.tensor([0.0, cy, 0.0], dtype=torch.float64), 1.0)


def _as_views(views: Sequence[PosmapView]) -> tuple[PosmapView, ...]:
    views = tuple(views)
    if not views or not all(isinstance(v, PosmapView) for v in views):
        raise TypeError(f"expected a non-empty sequence of PosmapView; got {views!r}")
    return views


def _np(x) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def frame_template(
    v_c: Tensor | np.ndarray,
    views: Sequence[PosmapView] = PUBLISHED_VIEWS,
    *,
    margin: float = FRAME_MARGIN,
    max_scale: float = 1.0,
) -> PosmapFraming:
    """Frame a subject from its canonical template (see the module docstring for the rule).

    Args:
        v_c: (V, 3) float canonical template vertices, metres.
        views: the posmap views.
        margin: half-size of the square every vertex must project into, in ndc.
        max_scale: the largest zoom allowed (1: never magnify beyond the published metric size).

    Returns:
        PosmapFraming with ``centre`` = the template's bbox centre and ``scale`` =
        min(max_scale, margin / largest |x_ndc| or |y_ndc| of the centred template at scale 1).
    """
    v = _np(v_c)
    check_shape("v_c", v, "V 3", where="frame_template", kind="float")
    check_finite("v_c", v, where="frame_template")
    if len(v) == 0:
        raise ShapeError("frame_template: field 'v_c' is empty; expected (V, 3) with V > 0")
    centre = 0.5 * (v.min(0) + v.max(0))
    M = np.stack([view.rotation()[:2] for view in _as_views(views)])  # (4, 2, 3)
    extent = float(np.abs(np.einsum("kij,vj->kvi", M, v - centre)).max())
    scale = max_scale if extent == 0 else min(max_scale, margin / extent)
    return PosmapFraming(torch.from_numpy(centre), float(scale)).validate()


def view_matrices(
    views: Sequence[PosmapView], framing: PosmapFraming, *, dtype=torch.float64, device=None
) -> Tensor:
    """(K, 4, 4) homogeneous matrices, one per view, canonical point → (x_ndc, y_ndc, z', 1).

    Args:
        views: K posmap views.
        framing: the subject's framing.
        dtype, device: of the result.
    """
    c = _np(framing.centre)
    mats = []
    for view in _as_views(views):
        R = view.rotation() * framing.scale
        m = np.eye(4)
        m[:3, :3] = R
        m[:3, 3] = -R @ c
        mats.append(m)
    return torch.from_numpy(np.stack(mats)).to(dtype=dtype, device=device)


def project_points(
    points_c: Tensor, views: Sequence[PosmapView], framing: PosmapFraming
) -> Tensor:
    """Project canonical points into every view as ``grid_sample`` coordinates (method §4.3).

    Keeps (x_ndc, y_ndc) and negates y, so −1 is the left / top edge and a pixel centre lands on
    its own pixel with ``align_corners=False``. There is no visibility test (method §4.3).

    Args:
        points_c: (..., N, 3) float canonical points, metres.
        views: K posmap views.
        framing: the subject's framing.

    Returns:
        (..., K, N, 2) grid coordinates (x → column, y → row), points_c's dtype and device.
    """
    check_shape("points_c", points_c, "* N 3", where="project_points", kind="float")
    M = view_matrices(views, framing, dtype=points_c.dtype, device=points_c.device)  # (K, 4, 4)
    xy = torch.einsum("kij,...nj->...kni", M[:, :2, :3], points_c) + M[:, None, :2, 3]
    return xy * torch.tensor([1.0, -1.0], dtype=xy.dtype, device=xy.device)  # (..., K, N, 2)


def ndc_to_pixels(ndc: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(..., 3) (x_ndc, y_ndc, z') → (..., 3) (u column, v row, depth) with centres at +0.5.

    Depth is −z', so smaller is nearer (the rasteriser's convention).
    """
    H, W = size
    u = (ndc[..., 0] + 1.0) * (0.5 * W)
    v = (1.0 - ndc[..., 1]) * (0.5 * H)
    return np.stack([u, v, -ndc[..., 2]], axis=-1)
