"""Shaded pictures of meshes and point clouds, and an error colour map, without OpenGL.

A mesh is rasterised once (:mod:`fite.geometry.raster`) and shaded per pixel with a Lambert term from
a light attached to the camera plus some ambient light. Faces are lit from both sides (|n·l|), so
open meshes and flipped windings look the same as closed ones. Pictures are (H, W, 3) uint8 RGB.
Rendering can be supersampled (drawn ``k`` times larger and averaged down) for smoother edges.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fite._util.checks import check_finite
from fite.errors import ShapeError
from fite.geometry.mesh import face_cross, vertex_normals
from fite.geometry.raster import (
    Fragments,
    as_size,
    interpolate_vertex_attributes,
    rasterize_triangles,
    splat_points,
)
from fite.viz.camera import Framing, View, frame_views, project

WHITE = (255, 255, 255)
MESH_COLOR = (0.78, 0.78, 0.80)  # light grey
POINT_COLOR = (0.55, 0.70, 0.90)  # light steel blue, so point clouds read apart from meshes
LIGHT_DIR = (-0.25, 0.35, 1.0)  # view frame (x right, y up, z to the camera): a headlight, a bit up-left
AMBIENT = 0.25
NORMAL_EPS = 1e-20  # squared length below which a normal counts as undefined
# Error colour map: blue (0) → cyan → green → yellow → red (vmax); (position, r, g, b).
_ERROR_STOPS = np.array([
    [0.00, 0.17, 0.25, 0.85],
    [0.30, 0.15, 0.75, 0.90],
    [0.50, 0.25, 0.80, 0.30],
    [0.72, 0.98, 0.85, 0.15],
    [1.00, 0.80, 0.08, 0.08],
])
NAN_COLOR = (0.5, 0.5, 0.5)


def _numpy(x, name: str, *, dtype=np.float64, finite: bool = True) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor
        x = x.detach().cpu().numpy()
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.number):
        raise ShapeError(f"field {name!r} has dtype {a.dtype}; expected numbers")
    a = a.astype(dtype, copy=False)
    if finite:
        check_finite(name, a)
    return a


def _rgb01(colors, name: str) -> np.ndarray:
    """uint8 0..255 or float 0..1 colours → float64 in [0, 1]."""
    c = np.asarray(colors.detach().cpu().numpy() if hasattr(colors, "detach") else colors)
    c = c.astype(np.float64) / 255.0 if np.issubdtype(c.dtype, np.integer) else c.astype(np.float64)
    if c.shape[-1:] == (4,):
        c = c[..., :3]
    if c.shape[-1:] != (3,) or c.ndim > 2:
        raise ShapeError(f"field {name!r} has shape {c.shape}; expected (3,) or (N, 3) RGB")
    return np.clip(np.nan_to_num(c, nan=0.5), 0.0, 1.0)


def _background(background, H: int, W: int) -> np.ndarray:
    bg = _rgb01(np.asarray(background), "background").reshape(3)
    return np.broadcast_to(bg, (H, W, 3)).copy()


def _light() -> np.ndarray:
    light = np.asarray(LIGHT_DIR, dtype=np.float64)
    return light / np.linalg.norm(light)


def _unit(n: np.ndarray) -> np.ndarray:
    """Normalise rows; undefined normals face the camera."""
    len2 = np.einsum("...c,...c->...", n, n)[..., None]
    out = n / np.sqrt(np.maximum(len2, NORMAL_EPS))
    bad = len2[..., 0] < NORMAL_EPS
    if bad.any():
        out[bad] = (0.0, 0.0, 1.0)
    return out


def _downsample(img: np.ndarray, k: int) -> np.ndarray:
    if k == 1:
        return img
    H, W = img.shape[0] // k, img.shape[1] // k
    return img.reshape(H, k, W, k, -1).mean(axis=(1, 3))


def _to_uint8(img01: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img01 * 255.0), 0, 255).astype(np.uint8)


def rasterize(
    vertices: np.ndarray, faces: np.ndarray, view: View, framing: Framing, size: int | Sequence[int]
) -> Fragments:
    """Project world-space vertices with ``view`` and ``framing``, then :func:`rasterize_triangles`."""
    return rasterize_triangles(project(vertices, view, framing, size), faces, size)


def render_mesh(
    vertices,
    faces,
    view: View | None = None,
    *,
    size: int | Sequence[int] = 512,
    colors=None,
    framing: Framing | None = None,
    background=WHITE,
    smooth: bool = True,
    ambient: float = AMBIENT,
    supersample: int = 1,
) -> np.ndarray:
    """Shaded orthographic picture of a triangle mesh.

    Args:
        vertices: (V, 3) float world vertices, metres (numpy or torch).
        faces: (F, 3) int vertex indices (either winding).
        view: the view (default front).
        size: picture size, an int or (H, W).
        colors: None (light grey), one (3,) colour, (V, 3) per-vertex colours (interpolated) or
            (F, 3) per-face colours; float in [0, 1] or uint8. When V == F, per-vertex.
        framing: world → pixel mapping; by default fitted to this mesh in this view.
        background: RGB of empty pixels, uint8 or float.
        smooth: interpolate vertex normals (True) or shade each face flat.
        ambient: share of the light that does not depend on the normal, in [0, 1].
        supersample: draw ``supersample`` times larger and average down (anti-aliasing).

    Returns:
        (H, W, 3) uint8 RGB picture.
    """
    v = _numpy(vertices, "vertices")
    f = _numpy(faces, "faces", dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ShapeError(f"field 'vertices' has shape {v.shape}; expected (V, 3) float")
    if f.size == 0:
        f = f.reshape(0, 3)
    view = View() if view is None else view
    H, W = as_size(size)
    k = max(int(supersample), 1)
    framing = frame_views(v, view, (H, W)) if framing is None else framing
    uvz = project(v, view, framing.scaled(k), (H * k, W * k))
    frags = rasterize_triangles(uvz, f, (H * k, W * k))
    img = _background(background, H * k, W * k)
    mask = frags.mask
    if mask.any():
        fid = frags.pix_to_face[mask]  # (P,)
        R = view.rotation()
        c = None if colors is None else _rgb01(colors, "colors")
        per_vertex = c is not None and c.ndim == 2 and len(c) == len(v)
        attrs = ([_unit(vertex_normals(v, f, method="faces", unit=False)) @ R.T] if smooth else []) + ([c] if per_vertex else [])
        blend = interpolate_vertex_attributes(frags, f, np.concatenate(attrs, 1))[mask] if attrs else None
        if smooth:
            n = _unit(blend[:, :3])  # (P, 3) view frame
        else:
            n = _unit(face_cross(v, f) @ R.T)[fid]  # (P, 3) view frame
        shade = ambient + (1.0 - ambient) * np.abs(n @ _light())  # (P,)
        if per_vertex:
            col = blend[:, -3:]
        else:
            col = _face_colors(c, fid, len(v), len(f))
        img[mask] = col * shade[:, None]
    return _to_uint8(_downsample(img, k))


def _face_colors(c: np.ndarray | None, fid: np.ndarray, V: int, F: int) -> np.ndarray:
    """(P, 3) colours of covered pixels from none, one or per-face colours."""
    if c is None:
        return np.broadcast_to(np.asarray(MESH_COLOR), (len(fid), 3))
    if c.ndim == 1:
        return np.broadcast_to(c, (len(fid), 3))
    if len(c) == F:
        return c[fid]
    raise ShapeError(f"field 'colors' has shape {c.shape}; expected (3,), (V={V}, 3) or (F={F}, 3)")


def render_points(
    points,
    normals=None,
    colors=None,
    view: View | None = None,
    *,
    size: int | Sequence[int] = 512,
    radius: float | None = None,
    framing: Framing | None = None,
    background=WHITE,
    ambient: float = AMBIENT,
    supersample: int = 1,
) -> np.ndarray:
    """Z-buffered splats of a point cloud, Lambert-shaded when normals are given.

    Without normals, points are shaded by depth (nearer is brighter) so that the shape reads.

    Args:
        points: (N, 3) float world points, metres.
        normals: optional (N, 3) float normals (any length, either orientation).
        colors: None, one (3,) colour or (N, 3) per-point colours; float in [0, 1] or uint8.
        view: the view (default front).
        size: picture size, an int or (H, W).
        radius: splat radius in output pixels (default: 1.5 px per 512 px of picture height, at
            least 1).
        framing: world → pixel mapping; by default fitted to these points in this view.
        background: RGB of empty pixels.
        ambient: share of the light that does not depend on the normal.
        supersample: draw ``supersample`` times larger and average down.

    Returns:
        (H, W, 3) uint8 RGB picture.
    """
    p = _numpy(points, "points")
    if p.ndim != 2 or p.shape[1] != 3:
        raise ShapeError(f"field 'points' has shape {p.shape}; expected (N, 3) float")
    view = View() if view is None else view
    H, W = as_size(size)
    k = max(int(supersample), 1)
    radius = max(1.0, 1.5 * H / 512) if radius is None else float(radius)
    framing = frame_views(p, view, (H, W)) if framing is None else framing
    uvz = project(p, view, framing.scaled(k), (H * k, W * k))
    frags = splat_points(uvz, (H * k, W * k), radius * k)
    img = _background(background, H * k, W * k)
    mask = frags.mask
    if mask.any():
        pid = frags.pix_to_face[mask]
        if normals is not None:
            n = _numpy(normals, "normals")
            if n.shape != p.shape:
                raise ShapeError(f"field 'normals' has shape {n.shape}; expected {p.shape} like points")
            shade = ambient + (1.0 - ambient) * np.abs(_unit(n[pid] @ view.rotation().T) @ _light())
        else:
            d = frags.depth[mask]
            span = max(float(d.max() - d.min()), 1e-9)
            shade = 1.0 - 0.45 * (d - d.min()) / span
        if colors is None:
            c = np.broadcast_to(np.asarray(POINT_COLOR), (len(pid), 3))
        else:
            c = _rgb01(colors, "colors")
            if c.ndim == 2 and len(c) != len(p):
                raise ShapeError(f"field 'colors' has shape {c.shape}; expected (3,) or (N={len(p)}, 3)")
            c = c[pid] if c.ndim == 2 else np.broadcast_to(c, (len(pid), 3))
        img[mask] = c * shade[:, None]
    return _to_uint8(_downsample(img, k))


def error_colors(values, vmax: float, *, vmin: float = 0.0) -> np.ndarray:
    """Map scalars to colours, blue at ``vmin`` through green and yellow to red at ``vmax``.

    Args:
        values: (N,) float values (e.g. point-to-surface distances, metres); clipped to
            [vmin, vmax]; NaN becomes grey.
        vmax: value drawn red; must exceed ``vmin``.
        vmin: value drawn blue.

    Returns:
        (N, 3) float64 RGB in [0, 1], usable as ``colors`` of the renderers.
    """
    x = _numpy(values, "values", finite=False).reshape(-1)
    if not np.isfinite(vmax) or not vmax > vmin:
        raise ShapeError(f"error colour range [{vmin}, {vmax}] is empty; expected vmax > vmin")
    t = np.clip((x - vmin) / (vmax - vmin), 0.0, 1.0)
    out = np.stack([np.interp(t, _ERROR_STOPS[:, 0], _ERROR_STOPS[:, k]) for k in (1, 2, 3)], 1)
    out[np.isnan(x)] = NAN_COLOR
    return out
