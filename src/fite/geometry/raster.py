"""Z-buffer rasterisation of triangles and splatting of points, on the CPU with numba.

Inputs are in screen space, as :func:`fite.viz.camera.project` returns them: (u, v, depth) with u
along the columns, v down the rows, pixel centres at +0.5 and depth growing away from the camera.
Each pixel is sampled once at its centre; the nearest surface wins (on a tie, the lower face or
point index). :func:`rasterize_triangles_reference` is a slow pure-numpy version for the tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np

from fite.errors import ConfigError, ShapeError

DEGENERATE_AREA = 1e-12  # squared pixels; triangles thinner than this cover no pixel centre


def as_size(size: int | Sequence[int]) -> tuple[int, int]:
    """``256`` or ``(H, W)`` → ``(H, W)`` positive ints."""
    hw = (int(size), int(size)) if np.isscalar(size) else tuple(int(s) for s in size)
    if len(hw) != 2 or min(hw) < 1:
        raise ConfigError(f"picture size {size!r}: expected a positive int or (H, W)")
    return hw  # type: ignore[return-value]


@dataclass(frozen=True)
class Fragments:
    """What each pixel sees.

    Attributes:
        pix_to_face: (H, W) int64 index of the nearest face (or point) per pixel, −1 where none.
        bary: (H, W, 3) float64 barycentric coordinates of the pixel centre in that face, summing
            to 1; zeros where none (point splats: all zeros).
        depth: (H, W) float64 depth of the surface, metres along the viewing direction (larger
            is farther); +inf where none.
    """

    pix_to_face: np.ndarray
    bary: np.ndarray
    depth: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: pixels that see something."""
        return self.pix_to_face >= 0


@numba.njit(cache=True, nogil=True, parallel=True)
def _raster_views_kernel(uvz, faces, pix_to_face, bary, depth):  # pragma: no cover - compiled
    """Z-buffer K views of one mesh at once; views run in parallel (one z-buffer each)."""
    K, H, W = depth.shape
    for k in numba.prange(K):
        for f in range(faces.shape[0]):
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            x0, y0, z0 = uvz[k, a, 0], uvz[k, a, 1], uvz[k, a, 2]
            x1, y1, z1 = uvz[k, b, 0], uvz[k, b, 1], uvz[k, b, 2]
            x2, y2, z2 = uvz[k, c, 0], uvz[k, c, 1], uvz[k, c, 2]
            area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
            if abs(area) < DEGENERATE_AREA:
                continue
            inv = 1.0 / area
            # Pixel j covers centre j + 0.5: columns ceil(xmin - 0.5) .. floor(xmax - 0.5).
            j0 = max(int(np.ceil(min(x0, x1, x2) - 0.5)), 0)
            j1 = min(int(np.floor(max(x0, x1, x2) - 0.5)), W - 1)
            i0 = max(int(np.ceil(min(y0, y1, y2) - 0.5)), 0)
            i1 = min(int(np.floor(max(y0, y1, y2) - 0.5)), H - 1)
            for i in range(i0, i1 + 1):
                py = i + 0.5
                for j in range(j0, j1 + 1):
                    px = j + 0.5
                    w0 = ((x1 - px) * (y2 - py) - (x2 - px) * (y1 - py)) * inv
                    if w0 < 0.0:
                        continue
                    w1 = ((x2 - px) * (y0 - py) - (x0 - px) * (y2 - py)) * inv
                    w2 = 1.0 - w0 - w1
                    if w1 < 0.0 or w2 < 0.0:
                        continue
                    z = w0 * z0 + w1 * z1 + w2 * z2
                    if z < depth[k, i, j]:
                        depth[k, i, j] = z
                        pix_to_face[k, i, j] = f
                        bary[k, i, j, 0] = w0
                        bary[k, i, j, 1] = w1
                        bary[k, i, j, 2] = w2


def rasterize_views(uvz: np.ndarray, faces: np.ndarray, size: int | Sequence[int]):
    """Z-buffer one mesh in K views at once (numba, views in parallel).

    Args:
        uvz: (K, V, 3) float64 screen coordinates per view (u column, v row, depth; smaller depth
            is nearer), pixel centres at +0.5, row 0 at the top.
        faces: (F, 3) int64 vertex indices; nothing is culled.
        size: picture size, an int or (H, W).

    Returns:
        pix_to_face (K, H, W) int64 (−1 = none), bary (K, H, W, 3) float64, depth (K, H, W) float64.
    """
    H, W = as_size(size)
    K = uvz.shape[0]
    pix_to_face = np.full((K, H, W), -1, dtype=np.int64)
    bary = np.zeros((K, H, W, 3), dtype=np.float64)
    depth = np.full((K, H, W), np.inf, dtype=np.float64)
    _raster_views_kernel(np.ascontiguousarray(uvz, dtype=np.float64),
                         np.ascontiguousarray(faces, dtype=np.int64), pix_to_face, bary, depth)
    return pix_to_face, bary, depth


@numba.njit(cache=True, nogil=True)
def _splat_kernel(uvz, radius, pix_to_point, depth):  # pragma: no cover - compiled
    H, W = depth.shape
    for n in range(uvz.shape[0]):
        u, v, z, r = uvz[n, 0], uvz[n, 1], uvz[n, 2], radius[n]
        j0 = max(int(np.ceil(u - r - 0.5)), 0)
        j1 = min(int(np.floor(u + r - 0.5)), W - 1)
        i0 = max(int(np.ceil(v - r - 0.5)), 0)
        i1 = min(int(np.floor(v + r - 0.5)), H - 1)
        r2 = r * r
        for i in range(i0, i1 + 1):
            dy = i + 0.5 - v
            for j in range(j0, j1 + 1):
                dx = j + 0.5 - u
                if dx * dx + dy * dy <= r2 and z < depth[i, j]:
                    depth[i, j] = z
                    pix_to_point[i, j] = n


@numba.njit(cache=True, nogil=True)
def _interp_kernel(pix_to_face, bary, faces, attr, out):  # pragma: no cover - compiled
    H, W = pix_to_face.shape
    for i in range(H):
        for j in range(W):
            f = pix_to_face[i, j]
            if f < 0:
                continue
            for k in range(3):
                w = bary[i, j, k]
                a = faces[f, k]
                for c in range(attr.shape[1]):
                    out[i, j, c] += w * attr[a, c]


def _check_screen(uvz, faces=None) -> tuple[np.ndarray, np.ndarray | None]:
    uvz = np.ascontiguousarray(uvz, dtype=np.float64)
    if uvz.ndim != 2 or uvz.shape[1] != 3:
        raise ShapeError(f"field 'uvz' has shape {uvz.shape}; expected (N, 3) float")
    if not np.isfinite(uvz).all():
        raise ShapeError("field 'uvz' contains NaN or Inf; expected finite screen coordinates")
    if faces is None:
        return uvz, None
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ShapeError(f"field 'faces' has shape {faces.shape}; expected (F, 3) int")
    if faces.size and (faces.min() < 0 or faces.max() >= len(uvz)):
        raise ShapeError(f"field 'faces' indexes outside [0, {len(uvz)})")
    return uvz, faces


def rasterize_triangles(uvz: np.ndarray, faces: np.ndarray, size: int | Sequence[int]) -> Fragments:
    """Z-buffer rasterisation of a triangle mesh in screen space (numba).

    Args:
        uvz: (V, 3) float screen coordinates (u column, v row, depth), see
            :func:`fite.viz.camera.project`.
        faces: (F, 3) int vertex indices; either winding (nothing is culled).
        size: picture size, an int or (H, W).

    Returns:
        Fragments with face ids, barycentrics (weights of ``faces[f, 0..2]``) and depth.
    """
    uvz, faces = _check_screen(uvz, faces)
    pix_to_face, bary, depth = rasterize_views(uvz[None], faces, size)
    return Fragments(pix_to_face[0], bary[0], depth[0])


def rasterize_triangles_reference(
    uvz: np.ndarray, faces: np.ndarray, size: int | Sequence[int]
) -> Fragments:
    """Slow reference for :func:`rasterize_triangles`: every pixel against every face at once.

    Builds (H·W, F) arrays, so it is meant for tiny meshes and pictures (tests).
    """
    uvz, faces = _check_screen(uvz, faces)
    H, W = as_size(size)
    rows, cols = np.mgrid[0:H, 0:W]
    p = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], axis=1)[:, None, :]  # (P, 1, 2)
    t = uvz[faces]  # (F, 3, 3)
    d = t[None, :, :, :2] - p[:, :, None, :]  # (P, F, 3, 2) corners relative to the pixel
    area = ((t[:, 1, 0] - t[:, 0, 0]) * (t[:, 2, 1] - t[:, 0, 1])
            - (t[:, 2, 0] - t[:, 0, 0]) * (t[:, 1, 1] - t[:, 0, 1]))  # (F,)
    ok = np.abs(area) >= DEGENERATE_AREA
    safe = np.where(ok, area, 1.0)

    def cross(k: int, m: int) -> np.ndarray:
        return d[..., k, 0] * d[..., m, 1] - d[..., m, 0] * d[..., k, 1]

    w0 = cross(1, 2) / safe
    w1 = cross(2, 0) / safe
    w = np.stack([w0, w1, 1.0 - w0 - w1], axis=-1)  # (P, F, 3)
    inside = (w >= 0).all(-1) & ok[None]
    z = np.where(inside, (w * t[None, :, :, 2]).sum(-1), np.inf)  # (P, F)
    best = np.argmin(z, axis=1)
    hit = np.isfinite(z[np.arange(len(z)), best])
    pix_to_face = np.where(hit, best, -1).reshape(H, W)
    bary = np.where(hit[:, None], w[np.arange(len(z)), best], 0.0).reshape(H, W, 3)
    depth = np.where(hit, z[np.arange(len(z)), best], np.inf).reshape(H, W)
    return Fragments(pix_to_face.astype(np.int64), bary, depth)


def interpolate_vertex_attributes(frags: Fragments, faces: np.ndarray, attr: np.ndarray) -> np.ndarray:
    """Blend per-vertex values with each pixel's barycentrics (numba).

    Args:
        frags: rasterisation of ``faces``.
        faces: (F, 3) int the faces that were rasterised.
        attr: (V, C) float per-vertex values (normals, colours, ...).

    Returns:
        (H, W, C) float64 interpolated values; zeros where no face.
    """
    attr = np.ascontiguousarray(attr, dtype=np.float64)
    if attr.ndim != 2:
        raise ShapeError(f"field 'attr' has shape {attr.shape}; expected (V, C) float")
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    out = np.zeros(frags.pix_to_face.shape + (attr.shape[1],), dtype=np.float64)
    _interp_kernel(frags.pix_to_face, frags.bary, faces, attr, out)
    return out


def splat_points(
    uvz: np.ndarray, size: int | Sequence[int], radius: float | np.ndarray = 1.5
) -> Fragments:
    """Z-buffered point splatting: each point covers a disc of ``radius`` pixels (numba).

    Args:
        uvz: (N, 3) float screen coordinates (u column, v row, depth).
        size: picture size, an int or (H, W).
        radius: disc radius in pixels, one for all points or (N,) per point; a pixel is covered
            when its centre lies within the radius.

    Returns:
        Fragments whose ``pix_to_face`` holds point indices (−1 = none); ``bary`` is all zeros.
    """
    uvz, _ = _check_screen(uvz)
    H, W = as_size(size)
    r = np.ascontiguousarray(np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(uvz),)))
    if not (np.isfinite(r).all() and (r >= 0).all()):
        raise ShapeError("field 'radius' must be finite and non-negative pixels")
    pix_to_point = np.full((H, W), -1, dtype=np.int64)
    depth = np.full((H, W), np.inf, dtype=np.float64)
    _splat_kernel(uvz, r, pix_to_point, depth)
    return Fragments(pix_to_point, np.zeros((H, W, 3)), depth)

