"""Canonical correspondences through the fixed skinning field: multi-start batched Broyden (§3.5).

A posed point x_d has canonical correspondences x_c solving Σ_j w_j(x_c) B_j [x_c; 1] = x_d, with
w the fixed diffused field and B_j(θ) = A_j(θ) A_j(θ_c)⁻¹ the canonical→posed bone transforms. Each
point starts from the inverse rigid transforms of a few named joints (``TemplateConfig.init_joints``),
and all starts of all points form one (P, 3) problem. The initial inverse Jacobian is the inverse of
the full Jacobian (weights' spatial gradient included, analytic trilinear); the "good Broyden" rank-1
update follows; iteration stops per start on convergence or divergence and the best iterate is kept.
The skinning is fixed, so nothing here needs gradients (no implicit differentiation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import torch
from torch import Tensor

from fite._util.checks import check_shape
from fite.body import SkinnedBody, invert_transforms
from fite.errors import BodyModelError
from fite.skinning import SkinningField
from fite.template._broyden_cpu import broyden_cpu

EPS_B = 1e-6  # method §3.5: the denominator guard of the Broyden update
FD_STEP = 1e-3  # metres; float32 round-off of x_d (~6e-8 m) then costs < 1e-4 relative


@dataclass(frozen=True)
class Correspondences:
    """Canonical candidates of posed points.

    Attributes:
        x_c: (B, N, I, 3) float32 best iterate per start, canonical metres.
        valid: (B, N, I) bool, residual below the convergence threshold.
        residual: (B, N, I) float32 best residual |x_d(x_c) − x_d|, metres.
        num_iterations: Broyden iterations run (the slowest chunk).
    """

    x_c: Tensor
    valid: Tensor
    residual: Tensor
    num_iterations: int


def bone_transforms(body: SkinnedBody, pose: Tensor, canonical_pose: Tensor) -> Tensor:
    """Canonical→posed bone transforms B_j(θ) = A_j(θ) · A_j(θ_c)⁻¹ (method §3.2).

    Args:
        pose: (B, J, 3) or (J, 3) axis-angle poses relative to the body's rest pose.
        canonical_pose: (J, 3) the canonical pose θ_c.

    Returns:
        (B, J, 4, 4) (or (J, 4, 4)) float64 transforms, no translation.
    """
    single = pose.ndim == 2
    A = body.kinematics(pose.reshape(-1, body.num_joints, 3)).A  # (B, J, 4, 4)
    A_c = body.kinematics(canonical_pose.to(A.dtype)).A[0]
    out = A @ invert_transforms(A_c)
    return out[0] if single else out


def init_joint_indices(joint_names: tuple[str, ...], names: tuple[str, ...]) -> list[int]:
    """Indices of the Broyden start joints, found by name; BodyModelError if none is present."""
    idx = [joint_names.index(n) for n in names if n in joint_names]
    if not idx:
        raise BodyModelError(
            f"body has none of the Broyden start joints {', '.join(names)}; "
            f"joints are {', '.join(joint_names)}"
        )
    return idx


class FieldSampler:
    """Channel-last copy of a SkinningField for fast trilinear queries on CPU; queries of points on
    another device go to a copy of the field on that device (made once).

    Reads exactly what ``SkinningField.query`` reads (``grid_sample``, align_corners=False, border
    padding) but gathers the J weights of each corner as one contiguous row: about 5× faster than
    ``grid_sample`` on a CPU, whose channel-first grid makes every channel a separate cache miss.

    Args:
        field: the field; its grid is copied once as (R³, J) float32.
    """

    def __init__(self, field: SkinningField) -> None:
        R, J = field.resolution, field.num_joints
        self.field = field
        self.R = R
        self.grid = field.grid.float().permute(1, 2, 3, 0).reshape(R**3, J).contiguous()
        self.lower = (field.centre - field.side / 2).float()
        self.scale = R / field.side  # cells per metre
        self._moved: dict[torch.device, SkinningField] = {}

    @property
    def num_joints(self) -> int:
        return int(self.grid.shape[1])

    def query(self, x_c: Tensor) -> Tensor:
        """(P, 3) float32 canonical points → (P, J) weights, as ``SkinningField.query``."""
        if x_c.device.type != "cpu":
            if x_c.device not in self._moved:
                self._moved[x_c.device] = self.field.to(x_c.device)
            return self._moved[x_c.device].query(x_c)
        x = x_c.detach().float().contiguous().numpy()
        lo = self.lower.numpy().astype(np.float32)
        out = np.empty((len(x), self.num_joints), dtype=np.float32)
        _trilinear(self.grid.numpy(), self.R, x, lo, np.float32(self.scale), out)
        return torch.from_numpy(out)


@numba.njit(parallel=True, fastmath=False, cache=True)
def _trilinear(grid, R, x, lo, scale, out):  # pragma: no cover - compiled
    J = grid.shape[1]
    for n in numba.prange(x.shape[0]):
        i = np.empty(3, np.int64)
        t = np.empty(3, np.float32)
        for a in range(3):
            s = (x[n, a] - lo[a]) * scale - np.float32(0.5)
            s = min(max(s, np.float32(0.0)), np.float32(R - 1))
            f = min(np.floor(s), np.float32(R - 2))
            i[a] = np.int64(f)
            t[a] = s - f
        for j in range(J):
            out[n, j] = 0.0
        for c in range(8):
            dx, dy, dz = c & 1, (c >> 1) & 1, (c >> 2) & 1
            wx = t[0] if dx else 1 - t[0]
            wy = t[1] if dy else 1 - t[1]
            wz = t[2] if dz else 1 - t[2]
            wc = wx * wy * wz
            row = ((i[2] + dz) * R + (i[1] + dy)) * R + (i[0] + dx)
            for j in range(J):
                out[n, j] += wc * grid[row, j]


def _blend(field: FieldSampler, x: Tensor, Bf: Tensor, frame: Tensor) -> tuple[Tensor, Tensor]:
    """Forward skinning of (P, 3) points of frames ``frame`` with (F, J, 16) transforms."""
    w = field.query(x)  # (P, J)
    if Bf.shape[0] == 1:
        T = w @ Bf[0]
    else:
        T = torch.empty(len(x), 16, dtype=x.dtype, device=x.device)
        for b in range(Bf.shape[0]):
            sel = frame == b
            T[sel] = w[sel] @ Bf[b]
    T = T.reshape(-1, 4, 4)
    return _mv(T[:, :3, :3], x) + T[:, :3, 3], T


def _mv(M: Tensor, v: Tensor) -> Tensor:
    """(P, 3, 3) @ (P, 3) elementwise: batched tiny matmuls are slow on CPU."""
    return (M * v[:, None, :]).sum(-1)


def _jacobian(field: FieldSampler, x: Tensor, Bf: Tensor, frame: Tensor) -> Tensor:
    """(P, 3, 3) full Jacobian ∂x_d/∂x_c (weight gradients included) by forward differences.

    One batched field query of 4P points; about 4× cheaper on CPU than the analytic trilinear
    ``SkinningField.gradient`` (8 gathers per point). Step ``FD_STEP`` stays inside a cell almost
    always, where trilinear interpolation is exactly linear along each axis.
    """
    P = len(x)
    e = torch.eye(3, dtype=x.dtype, device=x.device) * FD_STEP
    xs = torch.cat([x[None], x[None] + e[:, None, :]]).reshape(-1, 3)  # (4P, 3)
    f, _ = _blend(field, xs, Bf, frame.repeat(4))
    f = f.reshape(4, P, 3)
    return ((f[1:] - f[0]) / FD_STEP).permute(1, 2, 0)  # (P, 3, 3): [n, a, k] = ∂f_a/∂x_k


def broyden(
    field: FieldSampler,
    x_d: Tensor,
    x0: Tensor,
    Bf: Tensor,
    frame: Tensor,
    *,
    max_iterations: int = 50,
    convergence: float = 1e-5,
    divergence: float = 1.0,
) -> tuple[Tensor, Tensor, Tensor, int]:
    """Solve Σ w_j(x) B_j x = x_d for many independent starts (method §3.5).

    Args:
        field: the fixed skinning field (canonical frame), as a FieldSampler.
        x_d: (P, 3) float32 posed targets, metres.
        x0: (P, 3) float32 starts.
        Bf: (F, J, 16) float32 flattened canonical→posed transforms per frame.
        frame: (P,) int64 frame of each problem.
        max_iterations, convergence, divergence: as ``TemplateConfig``.

    Returns:
        x_best (P, 3), valid (P,) bool, r_best (P,) residuals in metres, iterations run.
    """
    with torch.no_grad():
        x = x0.clone()
        f0, _ = _blend(field, x, Bf, frame)
        g = f0 - x_d
        Jinv = torch.linalg.inv(_jacobian(field, x, Bf, frame))
        # An ill-conditioned start (NaN inverse) simply never converges.
        Jinv = torch.nan_to_num(Jinv, nan=0.0, posinf=0.0, neginf=0.0)
        upd = -_mv(Jinv, g)
        x_best, r_best = x.clone(), g.norm(dim=1)
        idx = torch.arange(len(x), device=x.device)
        it = 0
        for it in range(1, max_iterations + 1):  # noqa: B007 - the count is returned
            dx = upd
            x[idx] += dx
            fx, _ = _blend(field, x[idx], Bf, frame[idx])
            dg = fx - x_d[idx] - g[idx]
            g[idx] += dg
            r = g[idx].norm(dim=1)
            better = r < r_best[idx]
            bi = idx[better]
            r_best[bi] = r[better]
            x_best[bi] = x[bi]
            keep = (r_best[idx] > convergence) & (r < divergence)
            if not bool(keep.any()):
                break
            idx, dx, dg = idx[keep], dx[keep], dg[keep]
            Ji = Jinv[idx]
            vT = (dx[:, :, None] * Ji).sum(1)  # (n, 3) = dxᵀ Jinv
            a = dx - _mv(Ji, dg)
            b = (vT * dg).sum(1)
            b = b + EPS_B * torch.where(b >= 0, 1.0, -1.0)
            Ji = Ji + (a / b[:, None])[:, :, None] * vT[:, None, :]
            Jinv[idx] = Ji
            upd = -_mv(Ji, g[idx])
        return x_best, r_best < convergence, r_best, it


def find_correspondences(
    field: SkinningField | FieldSampler,
    x_d: Tensor,
    B: Tensor,
    init_idx: list[int],
    *,
    max_iterations: int = 50,
    convergence: float = 1e-5,
    divergence: float = 1.0,
    chunk_size: int = 200_000,
    backend: str = "auto",
) -> Correspondences:
    """All canonical candidates of posed points, one start per init joint (method §3.5).

    Args:
        field: the fixed skinning field.
        x_d: (B, N, 3) float posed points (no translation), metres.
        B: (B, J, 4, 4) float canonical→posed bone transforms (``bone_transforms``).
        init_idx: I joint indices whose inverse transforms give the starts.
        chunk_size: Broyden problems per batch.
        backend: ``torch`` (any device), ``numba`` (CPU kernel) or ``auto`` (numba on CPU).

    Returns:
        Correspondences with (B, N, I) candidates.
    """
    dims = check_shape("x_d", x_d, "B N 3", kind="float")
    check_shape("B", B, "B J 4 4", dims=dims, kind="float")
    Bsz, N, _ = x_d.shape
    I = len(init_idx)  # noqa: E741
    if not isinstance(field, FieldSampler):
        field = FieldSampler(field)
    x_d = x_d.float()
    B32 = B.float()
    Binv = invert_transforms(B[:, init_idx].double()).float()  # (B, I, 4, 4)
    x0 = (Binv[:, None, :, :3, :3] @ x_d[:, :, None, :, None])[..., 0] + Binv[:, None, :, :3, 3]
    # (B, N, I, 3): one start per init joint
    frame = torch.arange(Bsz, device=x_d.device)[:, None, None].expand(Bsz, N, I).reshape(-1)
    tgt = x_d[:, :, None, :].expand(Bsz, N, I, 3).reshape(-1, 3)
    x0 = x0.reshape(-1, 3)
    Bf = B32.reshape(Bsz, B.shape[1], 16)
    use_numba = backend == "numba" or (backend == "auto" and x_d.device.type == "cpu")
    outs, iters = [], 0
    for s in range(0, len(x0), chunk_size):
        sl = slice(s, s + chunk_size)
        fr = frame[sl]
        lo, hi = int(fr.min()), int(fr.max()) + 1
        kw = dict(max_iterations=max_iterations, convergence=convergence, divergence=divergence)
        if use_numba:
            res = broyden_cpu(field, tgt[sl].numpy(), x0[sl].numpy(), Bf[lo:hi].numpy(),
                              (fr - lo).numpy(), **kw)
            res = (*(torch.from_numpy(np.asarray(a)) for a in res[:3]), res[3])
        else:
            res = broyden(field, tgt[sl], x0[sl], Bf[lo:hi], fr - lo, **kw)
        outs.append(res[:3])
        iters = max(iters, res[3])
    x_c, valid, r = (torch.cat(t) for t in zip(*outs, strict=True))
    return Correspondences(
        x_c=x_c.reshape(Bsz, N, I, 3), valid=valid.reshape(Bsz, N, I),
        residual=r.reshape(Bsz, N, I), num_iterations=iters,
    )


def deduplicate(x_c: Tensor, valid: Tensor, distance: float) -> Tensor:
    """Valid mask with repeats removed: a candidate within ``distance`` of an earlier valid one of
    the same point is dropped. (..., I, 3), (..., I) → (..., I) bool."""
    d = torch.cdist(x_c, x_c)  # (..., I, I)
    I = x_c.shape[-2]  # noqa: E741
    earlier = torch.ones(I, I, dtype=torch.bool, device=x_c.device).tril(-1)  # [i, k]: k < i
    dup = ((d < distance) & earlier & valid[..., None, :]).any(-1)
    return valid & ~dup


def compact(x_c: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """Move each point's valid candidates first and cut to the largest count K.

    (N, I, 3), (N, I) → (N, K, 3), (N, K) with K = max valid per point (at least 1).
    """
    order = torch.argsort((~valid).to(torch.int8), dim=1, stable=True)
    K = max(1, int(valid.sum(1).max()))
    order = order[:, :K]
    return torch.gather(x_c, 1, order[..., None].expand(-1, -1, 3)), torch.gather(valid, 1, order)
