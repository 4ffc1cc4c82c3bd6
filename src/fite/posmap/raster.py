"""One-time z-buffer rasterisation of a subject's canonical template into its posmap views (method §4.1).

The published script draws the canonical template with OpenGL for every frame, colouring each
vertex with its posed position. Which surface point a pixel sees depends only on the canonical mesh
and the view, so fite rasterises once per subject into (face id, barycentrics, mask) and each pose's
posmap is a gather (:mod:`fite.posmap.gather`). The kernel is fite.viz's numba z-buffer (all views at once): each pixel
is sampled once at its centre, the nearest surface (largest z') wins, a depth tie goes to the lower
face index, nothing is culled, no near/far clipping. :func:`rasterize_template_reference` is a slow
numpy reference that intersects one ray per pixel with every triangle (Möller–Trumbore, in the
canonical frame), for the tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from fite._util.checks import check_finite, check_shape
from fite._util.tensors import dataclass_to
from fite.errors import ShapeError
from fite.geometry.raster import rasterize_views
from fite.posmap.views import (
    PosmapFraming,
    PosmapView,
    _as_views,
    _np,
    ndc_to_pixels,
    view_matrices,
)

__all__ = ["PosmapRaster", "rasterize_template", "rasterize_template_reference"]

RAY_PARALLEL = 1e-12  # |det| below this: the ray runs inside the triangle's plane (reference only)
REFERENCE_CHUNK = 1 << 22  # rays × faces per block in the reference


@dataclass(frozen=True)
class PosmapRaster:
    """Which template surface point each posmap pixel sees, for K views (fixed per subject).

    Attributes:
        pix_to_face: (K, H, W) int64 nearest face per pixel, −1 where none.
        bary: (K, H, W, 3) float32 barycentric weights of ``faces[f, 0..2]`` at the pixel centre,
            summing to 1; zeros where none.
        mask: (K, H, W) bool pixels that see the template (``pix_to_face >= 0``).
        faces: (F, 3) int64 the template's triangles.
        source_index: (3, 3P) int64 the gather's form of the same data, for the P covered pixels:
            entry [i, c·P + p] is the flat index 3·v + c into (V, 3) posed vertices of corner i of
            covered pixel p's face, channel c.
        source_weight: (3, 3P) float32 the barycentric weight of that corner.
        target_index: (3P,) int64 entry c·P + p is the flat index of channel c of covered pixel p
            in a (K, 3, H, W) posmap block: (3k + c)·H·W + row·W + col.
    """

    pix_to_face: Tensor
    bary: Tensor
    mask: Tensor
    faces: Tensor
    source_index: Tensor
    source_weight: Tensor
    target_index: Tensor

    @property
    def num_covered(self) -> int:
        """P, the covered pixels over all views."""
        return int(self.target_index.shape[0]) // 3

    @property
    def size(self) -> tuple[int, int]:
        return int(self.mask.shape[1]), int(self.mask.shape[2])

    @property
    def num_views(self) -> int:
        return int(self.mask.shape[0])

    def to(self, device=None, dtype=None) -> PosmapRaster:
        return dataclass_to(self, device, dtype)

    def validate(self) -> PosmapRaster:
        where = "posmap raster"
        dims = check_shape("pix_to_face", self.pix_to_face, "K H W", where=where, kind="int")
        check_shape("bary", self.bary, "K H W 3", dims=dims, where=where, kind="float")
        check_shape("mask", self.mask, "K H W", dims=dims, where=where, kind="bool")
        check_shape("faces", self.faces, "F 3", dims=dims, where=where, kind="int")
        check_shape("source_index", self.source_index, "3 Q", dims=dims, where=where, kind="int")
        check_shape("source_weight", self.source_weight, "3 Q", dims=dims, where=where, kind="float")
        check_shape("target_index", self.target_index, "Q", dims=dims, where=where, kind="int")
        if not torch.equal(self.mask, self.pix_to_face >= 0):
            raise ShapeError(f"{where}: field 'mask' differs from pix_to_face >= 0")
        return self


def _check_mesh(v_c, faces, size) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    v = _np(v_c)
    check_shape("v_c", v, "V 3", where="rasterize_template", kind="float")
    check_finite("v_c", v, where="rasterize_template")
    f = faces.detach().cpu().numpy() if isinstance(faces, Tensor) else np.asarray(faces)
    check_shape("faces", f, "F 3", where="rasterize_template", kind="int")
    f = np.ascontiguousarray(f, dtype=np.int64)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ShapeError(f"rasterize_template: field 'faces' indexes outside [0, {len(v)})")
    H, W = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
    if H < 1 or W < 1:
        raise ShapeError(f"rasterize_template: size must be positive; got {size}")
    return v, f, (H, W)


def _ndc(v: np.ndarray, views, framing) -> np.ndarray:
    """(V, 3) canonical → (K, V, 3) (x_ndc, y_ndc, z'), float64."""
    M = view_matrices(views, framing).numpy()  # (K, 4, 4)
    return np.einsum("kij,vj->kvi", M[:, :3, :3], v) + M[:, None, :3, 3]


def _assemble(pix_to_face: np.ndarray, bary: np.ndarray, faces: np.ndarray) -> PosmapRaster:
    K, H, W = pix_to_face.shape
    mask = pix_to_face >= 0
    pixels = np.flatnonzero(mask)  # (P,) k·HW + row·W + col, ascending
    vid = faces[pix_to_face.reshape(-1)[pixels]].T  # (3, P)
    wts = bary.reshape(-1, 3)[pixels].T.astype(np.float32)  # (3, P)
    ch = np.arange(3)[:, None]
    source = (3 * vid[:, None, :] + ch[None]).reshape(3, -1)  # (3, 3P)
    weight = np.broadcast_to(wts[:, None, :], (3, 3, len(pixels))).reshape(3, -1)  # (3, 3P)
    k, p = np.divmod(pixels, H * W)
    target = ((3 * k + ch) * (H * W) + p).reshape(-1)  # (3P,)
    return PosmapRaster(
        pix_to_face=torch.from_numpy(pix_to_face),
        bary=torch.from_numpy(bary.astype(np.float32)),
        mask=torch.from_numpy(mask),
        faces=torch.from_numpy(faces),
        source_index=torch.from_numpy(np.ascontiguousarray(source, dtype=np.int64)),
        source_weight=torch.from_numpy(np.ascontiguousarray(weight)),
        target_index=torch.from_numpy(np.ascontiguousarray(target, dtype=np.int64)),
    )


def rasterize_template(
    v_c: Tensor | np.ndarray,
    faces: Tensor | np.ndarray,
    views: Sequence[PosmapView],
    framing: PosmapFraming,
    size: int | Sequence[int],
) -> PosmapRaster:
    """Rasterise the canonical template once into every view (numba z-buffer, CPU).

    Args:
        v_c: (V, 3) float canonical template vertices, metres.
        faces: (F, 3) int triangles; either winding (nothing is culled).
        views: K posmap views.
        framing: the subject's framing (:func:`fite.posmap.frame_template`).
        size: posmap size, an int or (H, W).

    Returns:
        PosmapRaster on the CPU (move it with ``.to(device)``).
    """
    v, f, (H, W) = _check_mesh(v_c, faces, size)
    views = _as_views(views)
    uvz = np.ascontiguousarray(ndc_to_pixels(_ndc(v, views, framing), (H, W)))  # (K, V, 3)
    pix_to_face, bary, _ = rasterize_views(uvz, f, (H, W))  # the viz z-buffer, all views at once
    return _assemble(pix_to_face, bary, f)


def _rays(view_matrix: np.ndarray, H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel ray origins (on the plane z' = 0) and the direction of decreasing z', canonical frame."""
    inv = np.linalg.inv(view_matrix)  # (4, 4) ndc → canonical
    x = (2 * np.arange(W) + 1) / W - 1
    y = 1 - (2 * np.arange(H) + 1) / H
    yy, xx = np.meshgrid(y, x, indexing="ij")
    ndc = np.stack([xx.ravel(), yy.ravel(), np.zeros(H * W), np.ones(H * W)], axis=1)
    origins = (ndc @ inv.T)[:, :3]  # (P, 3)
    direction = -inv[:3, 2]  # canonical step for z' → z' − 1
    return origins, direction


def rasterize_template_reference(
    v_c, faces, views: Sequence[PosmapView], framing: PosmapFraming, size: int | Sequence[int]
) -> PosmapRaster:
    """Slow reference for :func:`rasterize_template`: one ray per pixel against every triangle.

    Each pixel's ray starts on the plane z' = 0 through the pixel centre and runs along the viewing
    direction; Möller–Trumbore gives the hit distance t and barycentrics, and the hit with the
    smallest t (largest z') wins, the lower face index on a tie. Meant for small meshes (tests).
    """
    v, f, (H, W) = _check_mesh(v_c, faces, size)
    views = _as_views(views)
    M = view_matrices(views, framing).numpy()
    tri = v[f]  # (F, 3, 3)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    K = len(views)
    pix_to_face = np.full((K, H * W), -1, dtype=np.int64)
    bary = np.zeros((K, H * W, 3))
    chunk = max(1, REFERENCE_CHUNK // max(len(f), 1))
    for k in range(K):
        origins, d = _rays(M[k], H, W)
        # A ray p = o + t·d starts at z' = 0; z' decreases along d. Hits with z' > 0 have t < 0.
        pvec = np.cross(d, e2)  # (F, 3)
        det = (e1 * pvec).sum(-1)  # (F,)
        ok = np.abs(det) > RAY_PARALLEL
        inv_det = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        for s in range(0, H * W, chunk):
            o = origins[s : s + chunk]
            tvec = o[:, None, :] - tri[None, :, 0]  # (P, F, 3)
            u = (tvec * pvec).sum(-1) * inv_det
            qvec = np.cross(tvec, e1[None])
            w = (qvec * d).sum(-1) * inv_det
            t = (qvec * e2[None]).sum(-1) * inv_det
            hit = ok[None] & (u >= 0) & (w >= 0) & (u + w <= 1)
            t = np.where(hit, t, np.inf)
            best = np.argmin(t, axis=1)  # first index on ties
            rows = np.arange(len(o))
            found = np.isfinite(t[rows, best])
            u_b, w_b = u[rows, best], w[rows, best]
            pix_to_face[k, s : s + chunk] = np.where(found, best, -1)
            bary[k, s : s + chunk] = np.where(
                found[:, None], np.stack([1 - u_b - w_b, u_b, w_b], axis=1), 0.0
            )
    return _assemble(pix_to_face.reshape(K, H, W), bary.reshape(K, H, W, 3), f)
