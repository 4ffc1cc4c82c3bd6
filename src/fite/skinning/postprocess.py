"""Assembly of the solved channels (method §2.5): clamp to [0, 1], fill empty voxels, renormalise.

Deviation (method §2.5): the published code divides by the channel sum without a guard, so a voxel
whose channels all clip to 0 becomes NaN. Here such a voxel takes the weights of its nearest body
vertex, and the division is guarded, so the field has no NaN anywhere.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from fite.geometry.knn import KDTree
from fite.skinning.grid import GridSpec


@nb.njit(parallel=True, fastmath=True, cache=True)
def _normalise(grid: np.ndarray, total: np.ndarray) -> None:  # pragma: no cover - numba
    J, R0, R1, R2 = grid.shape
    for k in nb.prange(R0):
        for j in range(R1):
            for i in range(R2):
                s = 0.0
                for c in range(J):
                    s += grid[c, k, j, i]
                total[k, j, i] = s
                if s > 0:
                    inv = 1.0 / s
                    for c in range(J):
                        grid[c, k, j, i] *= inv


def clamp_and_fill(
    grid: np.ndarray, spec: GridSpec, v_c: np.ndarray, w_body: np.ndarray, *, eps: float
) -> int:
    """Post-process a (J, R, R, R) float32 grid in place; return how many voxels were filled.

    Args:
        grid: (J, R, R, R) float32 solved weights, z-y-x.
        spec: its grid.
        v_c: (V, 3) canonical vertices; w_body: (V, J) their weights.
        eps: channel sum below which a voxel counts as empty.
    """
    np.clip(grid, 0.0, 1.0, out=grid)
    R = spec.resolution
    total = np.empty(grid.shape[1:], dtype=np.float32)
    _normalise(grid, total)
    empty = np.flatnonzero(total.ravel() < eps)
    if len(empty):
        iz, rem = np.divmod(empty, R * R)
        iy, ix = np.divmod(rem, R)
        centres = spec.lower + np.stack(
            [spec.cell_centres(ix), spec.cell_centres(iy), spec.cell_centres(iz)], axis=1
        )
        _, nearest = KDTree(v_c).query(centres, k=1)
        w = w_body[nearest].astype(np.float32)
        flat = grid.reshape(grid.shape[0], -1)
        flat[:, empty] = (w / np.maximum(w.sum(1, keepdims=True), eps)).T
    return int(len(empty))
