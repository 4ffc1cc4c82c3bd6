"""Template extraction (method §3.8): coarse-to-fine occupancy, marching cubes, largest component,
weights from the field, farthest-point samples with normals and weights.

Deviation (method §6.6): instead of the Cython MISE, a dense first level at ``coarse_resolution`` is
refined by doubling: values are trilinearly upsampled and re-evaluated exactly at the new grid points
of every cell that straddles the iso-level (and its 26 neighbours). Far from the surface the
upsampled values keep their sign, which is all marching cubes needs.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F

from fite.errors import MeshError
from fite.geometry.mesh import largest_component

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExtractedMesh:
    """Canonical template surface.

    Attributes:
        v: (V, 3) float64 vertices, metres; f: (F, 3) int64 faces, outward.
        num_evaluated: network evaluations used; resolution: finest cells per axis.
    """

    v: np.ndarray
    f: np.ndarray
    num_evaluated: int
    resolution: int


def _grid_points(lower: np.ndarray, side: float, R: int, idx: np.ndarray) -> np.ndarray:
    return lower + idx * (side / R)


def extract_levelset(
    logit_fn: Callable[[np.ndarray], np.ndarray],
    lower: np.ndarray,
    side: float,
    *,
    resolution: int,
    coarse_resolution: int,
    level: float = 0.0,
    fill_boxes: list[tuple[np.ndarray, np.ndarray]] | None = None,
    keep: str = "largest",
) -> ExtractedMesh:
    """Iso-surface of a greater-inside field over a cube, coarse to fine.

    Args:
        logit_fn: (N, 3) float32 points → (N,) float values (logits: level 0 = probability 0.5).
        lower: (3,) cube corner; side: cube side, metres.
        resolution: finest cells per axis; coarse_resolution: first level's (power-of-two ratio).
        fill_boxes: axis-aligned (lo, hi) boxes in which every slice across x is filled to the convex
            hull of its inside grid points (:func:`fill_slices_convex`) before marching cubes.
        keep: ``largest`` keeps the largest component by area; ``all`` keeps what marching cubes made
            (a baseline's floating pieces count against it in the metrics).

    Returns:
        ExtractedMesh (outward faces; the largest component by area unless ``keep="all"``).

    Raises:
        MeshError: when the field has no crossing of ``level`` in the cube.
    """
    from skimage.measure import marching_cubes

    lower = np.asarray(lower, dtype=np.float64)
    R = coarse_resolution
    ax = np.arange(R + 1)
    idx = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    vals = logit_fn(_grid_points(lower, side, R, idx).astype(np.float32)).reshape(R + 1, R + 1, R + 1)
    count = len(idx)
    while R < resolution:
        corners = [vals[a : a + R, b : b + R, c : c + R] > level
                   for a in (0, 1) for b in (0, 1) for c in (0, 1)]
        anyin = np.logical_or.reduce(corners)
        allin = np.logical_and.reduce(corners)
        active = anyin & ~allin  # (R, R, R) cells straddling the level
        active = F.max_pool3d(torch.from_numpy(active[None].astype(np.float32)), 3, 1, 1)[0] > 0
        active = active.numpy()
        up = F.interpolate(torch.from_numpy(vals)[None, None].float(), size=(2 * R + 1,) * 3,
                           mode="trilinear", align_corners=True)[0, 0].numpy()
        R *= 2
        need = np.zeros((R + 1,) * 3, dtype=bool)
        cells = np.argwhere(active)
        _mark(need, cells)
        pts = np.argwhere(need)
        if len(pts):
            up[need] = logit_fn(_grid_points(lower, side, R, pts).astype(np.float32))
        count += len(pts)
        vals = up
    if not (vals.max() > level > vals.min()):
        raise MeshError(f"occupancy has no {level} crossing in the extraction cube")
    for lo, hi in fill_boxes or ():
        fill_slices_convex(vals, lower, side / R, np.asarray(lo), np.asarray(hi), level)
    # The cube's faces count as outside, so a surface that reaches them is capped there and the
    # mesh is always closed (marching cubes leaves it open at the grid boundary otherwise).
    outside = min(float(vals.min()), level) - 1.0
    for a in range(3):
        sl = [slice(None)] * 3
        for end in (0, -1):
            sl[a] = end
            vals[tuple(sl)] = outside
    v, f, _, _ = marching_cubes(vals, level=level, gradient_direction="ascent", method="lewiner")
    v = lower + v.astype(np.float64) * (side / R)
    f = f.astype(np.int64)
    if keep == "largest":
        v, f = largest_component(v, f)
    if signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    return ExtractedMesh(v, f, count, R)


def fill_slices_convex(vals: np.ndarray, lower: np.ndarray, cell: float, lo: np.ndarray,
                       hi: np.ndarray, level: float) -> int:
    """Fill each x-slice of a box to the convex hull of its inside grid points, in place.

    Fingers a few millimetres apart, below the grid's cell, merge in some places and not in others,
    and marching cubes then makes handles (loops) of them. A slice's hull (grown by 0.75 cell) is one
    convex region, so a run of overlapping slices is a ball: the box holds no handle. Outside values
    in a hull are mirrored to inside (−v + 2·level), so the new surface passes halfway between grid
    points.
    Returns the number of grid points filled.
    """
    from scipy.spatial import ConvexHull

    n = vals.shape[0]
    a = np.clip(np.ceil((lo - lower) / cell).astype(int), 0, n - 1)
    b = np.clip(np.floor((hi - lower) / cell).astype(int), 0, n - 1)
    if np.any(b < a):
        return 0
    filled = 0
    jj, kk = np.meshgrid(np.arange(a[1], b[1] + 1), np.arange(a[2], b[2] + 1), indexing="ij")
    yz = np.stack([jj.ravel(), kk.ravel()], 1)
    for i in range(a[0], b[0] + 1):
        sl = vals[i, a[1] : b[1] + 1, a[2] : b[2] + 1].ravel()
        inside = sl > level
        if inside.sum() < 3 or inside.all():
            continue
        # hull grown by 0.75 cell: a digitally convex set whose points also touch along the grid
        # axes (marching cubes may split points that only touch diagonally); QJ: collinear sets too
        eq = ConvexHull(yz[inside].astype(np.float64), qhull_options="QJ").equations
        add = np.all(yz @ eq[:, :2].T + eq[:, 2] <= 0.75, axis=1) & ~inside
        if add.any():
            sl = sl.copy()
            sl[add] = 2 * level - sl[add]
            vals[i, a[1] : b[1] + 1, a[2] : b[2] + 1] = sl.reshape(jj.shape)
            filled += int(add.sum())
    return filled


@numba.njit(cache=True)
def _mark(need, cells):  # pragma: no cover - compiled
    for k in range(cells.shape[0]):
        i, j, m = 2 * cells[k, 0], 2 * cells[k, 1], 2 * cells[k, 2]
        for a in range(3):
            for b in range(3):
                for c in range(3):
                    need[i + a, j + b, m + c] = True


def signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    """Volume enclosed by a closed mesh; positive for outward faces."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


@numba.njit(cache=True)
def _fps_kernel(x, k, start):  # pragma: no cover - compiled
    n = x.shape[0]
    d = np.full(n, np.inf)
    out = np.empty(k, np.int64)
    cur = start
    for i in range(k):
        out[i] = cur
        best, arg = -1.0, 0
        for j in range(n):
            dx = x[j, 0] - x[cur, 0]
            dy = x[j, 1] - x[cur, 1]
            dz = x[j, 2] - x[cur, 2]
            dj = dx * dx + dy * dy + dz * dz
            if dj < d[j]:
                d[j] = dj
            if d[j] > best:
                best, arg = d[j], j
        cur = arg
    return out


def farthest_point_sampling(x: np.ndarray, k: int, *, start: int = 0) -> np.ndarray:
    """(k,) int64 indices of farthest-point samples of (N, 3) points, starting at ``start``."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    if k >= len(x):
        return np.arange(len(x), dtype=np.int64)
    return _fps_kernel(x, int(k), int(start))


def field_weights(field_query: Callable[[Tensor], Tensor], v: np.ndarray) -> np.ndarray:
    """(V, J) float32 skinning weights at template vertices, clamped to [0, 1] (method §3.8)."""
    w = field_query(torch.from_numpy(v).float())
    return w.clamp(0, 1).numpy().astype(np.float32)
