"""One grid level of the skinning system and its Jacobi-preconditioned block conjugate gradient.

The system matrix M = λ_r' L² + D is the same for every channel (D: data term on the band voxels,
``grid.DataTerm``), so a chunk of C channels is solved as one (C, R, R, R) block: each stencil pass
serves C right-hand sides, and every channel keeps its own CG scalars. Two interchangeable
backends: numba kernels on numpy arrays (CPU) and torch tensors (any device, the GPU path).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from fite.skinning import stencils, torch_ops
from fite.skinning.grid import DataTerm

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CGReport:
    """Iterations run and the worst per-channel relative residual ‖r‖_{D⁻¹} / ‖b‖_{D⁻¹} reached."""

    iterations: int
    relative_residual: float


class Level:
    """The system of one resolution on a box of its voxels: bi-Laplacian weight, data term, Jacobi.

    The box's outer two layers of voxels (on sides that are not faces of the cube) are a frame held
    at the starting values: the bi-Laplacian rows of the voxels inside the frame only reach voxels
    of the box, so solving inside the frame is exact for the box problem with those values fixed
    (the preconditioner is 0 on the frame, which keeps the frame unchanged).

    Args:
        R: resolution.
        data: the data term on this grid (all its voxels inside the box's interior).
        reg: factor of Σ(L̃w)² (bi-Laplacian weight in index units).
        box: ((z0, z1), (y0, y1), (x0, x1)) voxel ranges; None for the whole grid.
        backend: ``"numba"`` (numpy arrays) or ``"torch"``.
        device: torch device for the torch backend.
    """

    def __init__(
        self,
        R: int,
        data: DataTerm,
        reg: float,
        *,
        box: tuple[tuple[int, int], ...] | None = None,
        backend: str,
        device: torch.device,
    ) -> None:
        self.R, self.reg, self.backend, self.device = R, float(reg), backend, device
        self.box = tuple((0, R) for _ in range(3)) if box is None else tuple(box)
        self.shape = tuple(b - a for a, b in self.box)
        iz, rem = np.divmod(data.voxels, R * R)
        iy, ix = np.divmod(rem, R)
        local = np.stack([iz, iy, ix], axis=1) - np.array([a for a, _ in self.box])
        lo_ok = np.array([a == 0 for a, _ in self.box]) | (local >= 2).all(0)
        hi_ok = np.array([b == R for _, b in self.box]) | (local < np.array(self.shape) - 2).all(0)
        if not (lo_ok.all() and hi_ok.all()):
            raise ValueError("data term reaches the frame of the level's box")
        nz, ny, nx = self.shape
        voxels = (local[:, 0] * ny + local[:, 1]) * nx + local[:, 2]
        diag = reg * stencils.bilaplacian_diagonal(self.shape).ravel()
        diag[voxels] += data.matrix.diagonal()
        dinv = (1.0 / diag).reshape(self.shape)
        for axis, (a, b) in enumerate(self.box):
            sl = [slice(None)] * 3
            if a > 0:
                sl[axis] = slice(0, 2)
                dinv[tuple(sl)] = 0.0
            if b < R:
                sl[axis] = slice(self.shape[axis] - 2, None)
                dinv[tuple(sl)] = 0.0
        dinv = dinv.astype(np.float32)
        self.voxels_np = voxels
        self._lu = None
        self.rhs_np = data.rhs.astype(np.float32)
        self.matrix = data.matrix.astype(np.float32)
        if backend == "numba":
            self.dinv = dinv
        else:
            self.dinv = torch.from_numpy(dinv).to(device)
            m = self.matrix.tocsr()
            self.matrix_t = torch.sparse_csr_tensor(
                torch.from_numpy(m.indptr.astype(np.int64)),
                torch.from_numpy(m.indices.astype(np.int64)),
                torch.from_numpy(m.data),
                size=m.shape,
                check_invariants=True,
            ).to(device)
            self.voxels = torch.from_numpy(voxels).to(device)

    @property
    def slices(self) -> tuple[slice, ...]:
        """Index of the box in a (C, R, R, R) grid."""
        return (slice(None),) + tuple(slice(a, b) for a, b in self.box)

    # ----------------------------------------------------------------- backend primitives
    def zeros(self, C: int, *, full: bool = False):
        shape = (C, self.R, self.R, self.R) if full else (C, *self.shape)
        if self.backend == "numba":
            return np.zeros(shape, dtype=np.float32)
        return torch.zeros(shape, dtype=torch.float32, device=self.device)

    def rhs(self, channels: slice):
        """(C, R, R, R) right-hand side: the data term's, zero off the band."""
        b_band = self.rhs_np[:, channels].T  # (C, B)
        b = self.zeros(b_band.shape[0])
        if self.backend == "numba":
            b.reshape(b.shape[0], -1)[:, self.voxels_np] = b_band
        else:
            b.view(b.shape[0], -1)[:, self.voxels] = torch.from_numpy(
                np.ascontiguousarray(b_band)
            ).to(self.device)
        return b

    def matvec(self, p, out, tmp) -> None:
        """out = M p (tmp: scratch of p's shape)."""
        C = p.shape[0]
        if self.backend == "numba":
            stencils.bilaplacian(p, out, tmp, self.reg)
            pf, of = p.reshape(C, -1), out.reshape(C, -1)
            of[:, self.voxels_np] += (self.matrix @ pf[:, self.voxels_np].T).T
        else:
            out.copy_(torch_ops.bilaplacian(p, self.reg))
            pf, of = p.view(C, -1), out.view(C, -1)
            of[:, self.voxels] += (self.matrix_t @ pf[:, self.voxels].T).T

    def prolong(self, x):
        """Cell-centred trilinear upsampling of a whole (C, R/2, R/2, R/2) grid to R (border clamp)."""
        t = torch.from_numpy(x) if isinstance(x, np.ndarray) else x
        up = torch.nn.functional.interpolate(
            t[None], size=(self.R,) * 3, mode="trilinear", align_corners=False
        )[0]
        return up.numpy() if self.backend == "numba" else up.to(self.device)

    def solve_direct(self, full, channels: slice) -> CGReport:
        """Replace the whole grid ``full`` by the exact solution (sparse LU, one factorisation)."""
        if self._lu is None:
            R = self.R
            n = R**3
            lap1 = sp.diags([np.ones(R - 1), -_degrees(R), np.ones(R - 1)], [-1, 0, 1])
            eye = sp.identity(R)
            L = (
                sp.kron(sp.kron(lap1, eye), eye)
                + sp.kron(sp.kron(eye, lap1), eye)
                + sp.kron(sp.kron(eye, eye), lap1)
            ).tocsr()
            M = self.reg * (L @ L)
            D = self.matrix.tocoo()
            M = M + sp.csr_matrix(
                (D.data.astype(np.float64), (self.voxels_np[D.row], self.voxels_np[D.col])),
                shape=(n, n),
            )
            self._lu = spla.splu(M.tocsc())
        b = np.zeros((self.R**3, channels.stop - channels.start))
        b[self.voxels_np] = self.rhs_np[:, channels]
        x = self._lu.solve(b).T.reshape(-1, self.R, self.R, self.R).astype(np.float32)
        full[...] = x if self.backend == "numba" else torch.from_numpy(x).to(self.device)
        return CGReport(0, 0.0)

    def solve_in_place(self, full, channels: slice, *, tol: float, max_iterations: int) -> CGReport:
        """Solve this level's box inside ``full`` (C, R, R, R), starting from its current values."""
        sub = full[self.slices]
        x = np.ascontiguousarray(sub) if self.backend == "numba" else sub.contiguous()
        rep = self.solve(self.rhs(channels), x, tol=tol, max_iterations=max_iterations)
        full[self.slices] = x
        return rep

    # ----------------------------------------------------------------- solve
    def solve(self, b, x, *, tol: float, max_iterations: int) -> CGReport:
        """Block PCG for M x = b from the start ``x`` (updated in place)."""
        ops = stencils if self.backend == "numba" else torch_ops
        xp = np if self.backend == "numba" else torch
        C = b.shape[0]
        r, q, tmp = self.zeros(C), self.zeros(C), self.zeros(C)
        p = self.zeros(C)
        b_norm = _as_np(ops.precondition(b, self.dinv, p))
        self.matvec(x, q, tmp)
        if self.backend == "numba":
            np.subtract(b, q, out=r)
        else:
            torch.sub(b, q, out=r)
        rz = _as_np(ops.precondition(r, self.dinv, p))
        target = (tol**2) * np.maximum(b_norm, 1e-30)
        it = 0
        while it < max_iterations and np.any(rz > target):
            self.matvec(p, q, tmp)
            pq = _as_np(ops.dot_channels(p, q))
            alpha = np.where(pq > 0, rz / np.where(pq > 0, pq, 1.0), 0.0)
            rz_new = _as_np(ops.update_solution(x, r, p, q, self.dinv, _to(xp, alpha, x)))
            beta = np.where(rz > 0, rz_new / np.where(rz > 0, rz, 1.0), 0.0)
            ops.update_direction(p, r, self.dinv, _to(xp, beta, x))
            rz = rz_new
            it += 1
        rel = float(np.sqrt(np.max(rz / np.maximum(b_norm, 1e-30))))
        log.debug("level %d: %d CG iterations, relative residual %.2e", self.R, it, rel)
        return CGReport(it, rel)


def _degrees(n: int) -> np.ndarray:
    d = np.full(n, 2.0)
    d[0] = d[-1] = 1.0
    return d


def _as_np(v) -> np.ndarray:
    return v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v)


def _to(xp, v: np.ndarray, like):
    if xp is np:
        return v.astype(np.float64)
    return torch.from_numpy(v).to(like.device)
