"""Compiled CPU path of the multi-start Broyden solve (method §3.5), one thread-parallel kernel.

Same algorithm, stopping rules and outputs as ``correspondence.broyden`` (which is the device-generic
torch reference and is compared with this kernel in the tests), but each start iterates inside one
compiled loop with the field sampled channel-last, so no (P, J) or (P, 3, 3) temporaries are made and
no start waits for the others. The initial inverse Jacobian is the inverse of the full forward-
difference Jacobian (weight gradients included). Arithmetic is float64; the grid is read as float32.
"""

from __future__ import annotations

import numba
import numpy as np

FD_STEP = 1e-3  # metres, as correspondence.FD_STEP
EPS_B = 1e-6  # method §3.5


@numba.njit(cache=True, inline="always")
def _skin(grid, R, lo, scale, B, x, w, out):  # pragma: no cover - compiled
    """out = Σ_j w_j(x) B_j [x; 1]; w (J,) workspace; B (J, 12) rows 0-2 of the 4×4s."""
    J = grid.shape[1]
    i0 = np.empty(3, np.int64)
    t = np.empty(3, np.float64)
    for a in range(3):
        s = (x[a] - lo[a]) * scale - 0.5
        s = min(max(s, 0.0), R - 1.0)
        f = min(np.floor(s), R - 2.0)
        i0[a] = np.int64(f)
        t[a] = s - f
    for j in range(J):
        w[j] = 0.0
    for c in range(8):
        dx, dy, dz = c & 1, (c >> 1) & 1, (c >> 2) & 1
        wc = (t[0] if dx else 1 - t[0]) * (t[1] if dy else 1 - t[1]) * (t[2] if dz else 1 - t[2])
        row = ((i0[2] + dz) * R + (i0[1] + dy)) * R + (i0[0] + dx)
        for j in range(J):
            w[j] += wc * grid[row, j]
    for a in range(3):
        acc = 0.0
        for j in range(J):
            acc += w[j] * (B[j, 4 * a] * x[0] + B[j, 4 * a + 1] * x[1] + B[j, 4 * a + 2] * x[2]
                           + B[j, 4 * a + 3])
        out[a] = acc


@numba.njit(cache=True, inline="always")
def _inv3(M, out):  # pragma: no cover - compiled
    """3×3 inverse by cofactors into ``out``; zeros when singular (the start then never converges)."""
    c00 = M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]
    c01 = M[1, 2] * M[2, 0] - M[1, 0] * M[2, 2]
    c02 = M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]
    det = M[0, 0] * c00 + M[0, 1] * c01 + M[0, 2] * c02
    if abs(det) < 1e-12:
        out[:] = 0.0
        return
    d = 1.0 / det
    out[0, 0] = c00 * d
    out[1, 0] = c01 * d
    out[2, 0] = c02 * d
    out[0, 1] = (M[0, 2] * M[2, 1] - M[0, 1] * M[2, 2]) * d
    out[1, 1] = (M[0, 0] * M[2, 2] - M[0, 2] * M[2, 0]) * d
    out[2, 1] = (M[0, 1] * M[2, 0] - M[0, 0] * M[2, 1]) * d
    out[0, 2] = (M[0, 1] * M[1, 2] - M[0, 2] * M[1, 1]) * d
    out[1, 2] = (M[0, 2] * M[1, 0] - M[0, 0] * M[1, 2]) * d
    out[2, 2] = (M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]) * d


@numba.njit(parallel=True, cache=True)
def broyden_kernel(grid, R, lo, scale, Bf, frame, x_d, x0, max_iter, cvg, dvg,
                   x_best, r_best, n_iter):  # pragma: no cover - compiled
    """Solve every start; fills x_best (P, 3), r_best (P,), n_iter (P,)."""
    J = grid.shape[1]
    for n in numba.prange(x0.shape[0]):
        B = Bf[frame[n]]
        w = np.empty(J)
        x = np.empty(3)
        xd = np.empty(3)
        xb = np.empty(3)
        f = np.empty(3)
        g = np.empty(3)
        dg = np.empty(3)
        dx = np.empty(3)
        xk = np.empty(3)
        vT = np.empty(3)
        av = np.empty(3)
        Jm = np.empty((3, 3))
        Ji = np.empty((3, 3))
        for a in range(3):
            x[a] = x0[n, a]
            xd[a] = x_d[n, a]
        _skin(grid, R, lo, scale, B, x, w, g)
        for k in range(3):
            for a in range(3):
                xk[a] = x[a]
            xk[k] += FD_STEP
            _skin(grid, R, lo, scale, B, xk, w, f)
            for a in range(3):
                Jm[a, k] = (f[a] - g[a]) / FD_STEP
        _inv3(Jm, Ji)
        rb = 0.0
        for a in range(3):
            g[a] -= xd[a]
            rb += g[a] * g[a]
            xb[a] = x[a]
        rb = np.sqrt(rb)
        for a in range(3):
            dx[a] = -(Ji[a, 0] * g[0] + Ji[a, 1] * g[1] + Ji[a, 2] * g[2])
        it = 0
        for it in range(1, max_iter + 1):  # noqa: B007
            for a in range(3):
                x[a] += dx[a]
            _skin(grid, R, lo, scale, B, x, w, f)
            r = 0.0
            for a in range(3):
                gn = f[a] - xd[a]
                dg[a] = gn - g[a]
                g[a] = gn
                r += gn * gn
            r = np.sqrt(r)
            if r < rb:
                rb = r
                for a in range(3):
                    xb[a] = x[a]
            if not (rb > cvg and r < dvg):
                break
            b = 0.0
            for a in range(3):
                vT[a] = dx[0] * Ji[0, a] + dx[1] * Ji[1, a] + dx[2] * Ji[2, a]
                av[a] = dx[a] - (Ji[a, 0] * dg[0] + Ji[a, 1] * dg[1] + Ji[a, 2] * dg[2])
            for a in range(3):
                b += vT[a] * dg[a]
            b = b + (EPS_B if b >= 0 else -EPS_B)
            for a in range(3):
                for c in range(3):
                    Ji[a, c] += av[a] / b * vT[c]
            for a in range(3):
                dx[a] = -(Ji[a, 0] * g[0] + Ji[a, 1] * g[1] + Ji[a, 2] * g[2])
        for a in range(3):
            x_best[n, a] = xb[a]
        r_best[n] = rb
        n_iter[n] = it


def broyden_cpu(sampler, x_d, x0, Bf, frame, *, max_iterations, convergence, divergence):
    """numpy-facing wrapper: (P, 3) float32 arrays, Bf (F, J, 16) → x_best, valid, r_best, iters."""
    P = len(x0)
    x_best = np.empty((P, 3), np.float64)
    r_best = np.empty(P, np.float64)
    n_iter = np.zeros(P, np.int64)
    B12 = np.ascontiguousarray(Bf.reshape(Bf.shape[0], Bf.shape[1], 16)[:, :, :12], np.float64)
    broyden_kernel(sampler.grid.numpy(), sampler.R, sampler.lower.double().numpy(),
                   float(sampler.scale), B12, np.ascontiguousarray(frame, np.int64),
                   np.ascontiguousarray(x_d, np.float32), np.ascontiguousarray(x0, np.float32),
                   int(max_iterations), float(convergence), float(divergence),
                   x_best, r_best, n_iter)
    return x_best.astype(np.float32), r_best < convergence, r_best.astype(np.float32), \
        int(n_iter.max()) if P else 0
