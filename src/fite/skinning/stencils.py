"""CPU (numba) grid kernels of the diffused-skinning solve (method §2.4): the Neumann graph Laplacian,
the bi-Laplacian apply, the fused conjugate-gradient updates and the trilinear gather of a grid.

Arrays are channel-first ``(C, R, R, R)`` float32 grids in z-y-x order (the layout ``grid_sample``
reads), so the innermost loop runs along x and vectorises. The Laplacian is the graph Laplacian of
the voxel grid: a missing neighbour at the cube's faces contributes nothing, which is the zero-flux
(Neumann-like, "free") boundary; its only null vectors are constants. The torch twin of every
kernel lives in ``torch_ops.py``; the tests check that both agree.
"""

from __future__ import annotations

import numba as nb
import numpy as np

_NB = {"parallel": True, "fastmath": True, "cache": True, "nogil": True}


@nb.njit(**_NB)
def laplacian(x: np.ndarray, out: np.ndarray, scale: float) -> None:  # pragma: no cover - numba
    """out = scale · L x, L the 7-point graph Laplacian with zero-flux faces; x, out (C, R0, R1, R2)."""
    C, R0, R1, R2 = x.shape
    for ck in nb.prange(C * R0):
        c = ck // R0
        k = ck % R0
        km = max(k - 1, 0)
        kp = min(k + 1, R0 - 1)
        for j in range(R1):
            jm = max(j - 1, 0)
            jp = min(j + 1, R1 - 1)
            a = x[c, k, j]
            b = x[c, km, j]
            d = x[c, kp, j]
            e = x[c, k, jm]
            f = x[c, k, jp]
            o = out[c, k, j]
            # clamped neighbours give (x - x) = 0 across a face: the Neumann boundary
            o[0] = scale * (b[0] + d[0] + e[0] + f[0] + a[1] - 5.0 * a[0])
            for i in range(1, R2 - 1):
                o[i] = scale * (b[i] + d[i] + e[i] + f[i] + a[i - 1] + a[i + 1] - 6.0 * a[i])
            i = R2 - 1
            o[i] = scale * (b[i] + d[i] + e[i] + f[i] + a[i - 1] - 5.0 * a[i])


@nb.njit(**_NB)
def update_solution(
    x: np.ndarray, r: np.ndarray, p: np.ndarray, q: np.ndarray, dinv: np.ndarray, alpha: np.ndarray
) -> np.ndarray:  # pragma: no cover - numba
    """x += α p; r −= α q; return per-channel Σ r·D⁻¹r (Jacobi-preconditioned residual norm²)."""
    C, R0, R1, R2 = x.shape
    part = np.zeros(C * R0)
    for ck in nb.prange(C * R0):
        c = ck // R0
        k = ck % R0
        a = alpha[c]
        s = 0.0
        for j in range(R1):
            for i in range(R2):
                x[c, k, j, i] += a * p[c, k, j, i]
                rv = r[c, k, j, i] - a * q[c, k, j, i]
                r[c, k, j, i] = rv
                s += rv * rv * dinv[k, j, i]
        part[ck] = s
    return part.reshape(C, R0).sum(axis=1)


@nb.njit(**_NB)
def update_direction(
    p: np.ndarray, r: np.ndarray, dinv: np.ndarray, beta: np.ndarray
) -> None:  # pragma: no cover - numba
    """p = D⁻¹ r + β p, per channel β."""
    C, R0, R1, R2 = p.shape
    for ck in nb.prange(C * R0):
        c = ck // R0
        k = ck % R0
        b = beta[c]
        for j in range(R1):
            for i in range(R2):
                p[c, k, j, i] = dinv[k, j, i] * r[c, k, j, i] + b * p[c, k, j, i]


@nb.njit(**_NB)
def dot_channels(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # pragma: no cover - numba
    """Per-channel Σ a·b of two (C, R0, R1, R2) grids, accumulated in float64."""
    C, R0, R1, R2 = a.shape
    part = np.zeros(C * R0)
    for ck in nb.prange(C * R0):
        c = ck // R0
        k = ck % R0
        s = 0.0
        for j in range(R1):
            for i in range(R2):
                s += a[c, k, j, i] * b[c, k, j, i]
        part[ck] = s
    return part.reshape(C, R0).sum(axis=1)


@nb.njit(**_NB)
def precondition(r: np.ndarray, dinv: np.ndarray, out: np.ndarray) -> np.ndarray:  # pragma: no cover
    """out = D⁻¹ r; return per-channel Σ r·out."""
    C, R0, R1, R2 = r.shape
    part = np.zeros(C * R0)
    for ck in nb.prange(C * R0):
        c = ck // R0
        k = ck % R0
        s = 0.0
        for j in range(R1):
            for i in range(R2):
                z = dinv[k, j, i] * r[c, k, j, i]
                out[c, k, j, i] = z
                s += z * r[c, k, j, i]
        part[ck] = s
    return part.reshape(C, R0).sum(axis=1)


def bilaplacian(x: np.ndarray, out: np.ndarray, tmp: np.ndarray, scale: float) -> None:
    """out = scale · L(L x) (the discrete bi-Laplacian LᵀL = L², L symmetric); tmp is scratch."""
    laplacian(x, tmp, 1.0)
    laplacian(tmp, out, float(scale))


def bilaplacian_diagonal(shape: tuple[int, int, int]) -> np.ndarray:
    """(R0, R1, R2) float64 diagonal of L²: deg² + deg, deg the number of in-grid neighbours."""
    deg = np.zeros(shape)
    for axis, n in enumerate(shape):
        d = np.full(n, 2.0)
        d[0] = d[-1] = 1.0 if n > 1 else 0.0
        sh = [1, 1, 1]
        sh[axis] = n
        deg = deg + d.reshape(sh)
    return deg * deg + deg
