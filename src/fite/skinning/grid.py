"""The skinning grid's geometry and its trilinear interpolation operators (method §2.4, §2.6).

The cube has side E = 1.1 × the largest extent of the canonical body's bounding box and is centred
on that box. A grid of resolution R stores values at the cell centres c − E/2 + (i + ½)·E/R, so that
``grid_sample(align_corners=False)`` with u = 2(x − c)/E reads them exactly. Here the same trilinear
interpolant (value and gradient) is written as sparse matrices over the grid's voxels, the data
term of the solve.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

CUBE_SCALE = 1.1  # method §2.4: PointInterpolant's --scale default


@dataclass(frozen=True)
class GridSpec:
    """A cubic cell-centred grid.

    Attributes:
        centre: (3,) float64 cube centre (the bbox centre), metres, x-y-z.
        side: cube side E, metres.
        resolution: R cells per axis.
    """

    centre: np.ndarray
    side: float
    resolution: int

    @classmethod
    def around(cls, points: np.ndarray, resolution: int, *, scale: float = CUBE_SCALE) -> GridSpec:
        """The cube of side ``scale`` × max bbox extent of (N, 3) ``points``, centred on their bbox."""
        lo, hi = points.min(0), points.max(0)
        return cls(
            np.asarray((lo + hi) / 2, dtype=np.float64), float(scale * (hi - lo).max()), resolution
        )

    @property
    def spacing(self) -> float:
        """Cell size h = E / R, metres."""
        return self.side / self.resolution

    @property
    def lower(self) -> np.ndarray:
        """(3,) the cube's minimum corner."""
        return self.centre - self.side / 2

    def with_resolution(self, resolution: int) -> GridSpec:
        return GridSpec(self.centre, self.side, resolution)

    def to_index(self, x: np.ndarray) -> np.ndarray:
        """(N, 3) metres → (N, 3) continuous cell-centre index coordinates s (voxel i sits at s = i)."""
        return (np.asarray(x, dtype=np.float64) - self.lower) / self.spacing - 0.5

    def cell_centres(self, axis_index: np.ndarray) -> np.ndarray:
        """Metric coordinate of cell centres i (any shape) along one axis, relative to ``lower``."""
        return (np.asarray(axis_index, dtype=np.float64) + 0.5) * self.spacing


def trilinear_corners(s: np.ndarray, R: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corner voxels and weights of the cell-centred trilinear interpolant at index coordinates s.

    Args:
        s: (N, 3) float64 continuous index coordinates, x-y-z (see ``GridSpec.to_index``).
        R: grid resolution.

    Returns:
        flat: (N, 8) int64 flat voxel indices (z·R² + y·R + x).
        w: (N, 8) float64 value weights (border-clamped, as grid_sample's border padding).
        dw: (N, 8, 3) float64 weights of the x-, y-, z-derivatives, per index unit (divide by h for
            metres).
    """
    s = np.clip(s, 0.0, R - 1.0)
    i0 = np.minimum(np.floor(s).astype(np.int64), R - 2)
    t = s - i0  # (N, 3) in [0, 1]
    flat = np.empty((len(s), 8), dtype=np.int64)
    w = np.empty((len(s), 8))
    dw = np.empty((len(s), 8, 3))
    for corner in range(8):
        o = np.array([(corner >> 0) & 1, (corner >> 1) & 1, (corner >> 2) & 1])
        idx = i0 + o
        flat[:, corner] = (idx[:, 2] * R + idx[:, 1]) * R + idx[:, 0]
        f = np.where(o == 1, t, 1.0 - t)  # (N, 3) per-axis factors
        df = np.where(o == 1, 1.0, -1.0)  # d factor / d t
        w[:, corner] = f.prod(1)
        dw[:, corner, 0] = df[0] * f[:, 1] * f[:, 2]
        dw[:, corner, 1] = f[:, 0] * df[1] * f[:, 2]
        dw[:, corner, 2] = f[:, 0] * f[:, 1] * df[2]
    return flat, w, dw


@dataclass(frozen=True)
class DataTerm:
    """The value + gradient data term restricted to the voxels it touches.

    Attributes:
        voxels: (B,) int64 sorted flat indices of the touched voxels ("band").
        matrix: (B, B) scipy CSR, float64: λ_v AᵀΩA + λ_g' Σ_d G_dᵀΩG_d on the band.
        rhs: (B, C) float64: λ_v AᵀΩv + λ_g' Σ_d G_dᵀΩ(h g_d).
    """

    voxels: np.ndarray
    matrix: sp.csr_matrix
    rhs: np.ndarray


def build_data_term(
    spec: GridSpec,
    points: np.ndarray,
    values: np.ndarray,
    gradients: np.ndarray,
    sample_weight: np.ndarray,
    *,
    value_weight: float,
    gradient_weight: float,
) -> DataTerm:
    """Assemble the normal equations of the data term on grid ``spec``.

    Args:
        spec: the grid.
        points: (N, 3) float64 sample positions, metres.
        values: (N, C) float64 target values.
        gradients: (N, C, 3) float64 target gradients, per metre, x-y-z.
        sample_weight: (N,) float64 weight ω of each sample.
        value_weight: factor of Σω(f − v)² (already in this grid's normalisation).
        gradient_weight: factor of Σω|∇_s f − h g|², ∇_s the gradient in index units.
    """
    R = spec.resolution
    flat, w, dw = trilinear_corners(spec.to_index(points), R)
    voxels, inv = np.unique(flat.ravel(), return_inverse=True)
    cols = inv.reshape(flat.shape)  # (N, 8) band-local columns
    N, B = len(points), len(voxels)
    rows = np.repeat(np.arange(N), 8)

    def mat(vals: np.ndarray) -> sp.csr_matrix:
        return sp.csr_matrix((vals.ravel(), (rows, cols.ravel())), shape=(N, B))

    om = sp.diags(sample_weight)
    A = mat(w)
    M = value_weight * (A.T @ om @ A)
    rhs = value_weight * (A.T @ (sample_weight[:, None] * values))
    h = spec.spacing
    if gradient_weight > 0:
        for d in range(3):
            G = mat(dw[:, :, d])
            M = M + gradient_weight * (G.T @ om @ G)
            rhs = rhs + gradient_weight * (G.T @ (sample_weight[:, None] * h * gradients[:, :, d]))
    return DataTerm(voxels, sp.csr_matrix(M), np.asarray(rhs))
