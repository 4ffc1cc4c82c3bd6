"""Torch twin of ``stencils.py`` (the GPU code path of the skinning solve, method §2.4).

Same grids, same Neumann graph Laplacian, same fused CG updates, written with tensor slicing so that
they run on any device; on a 2-core CPU they are 10–20× slower than the numba kernels, which is why
the CPU path uses numba. Float32 grids, float64 per-channel reductions.
"""

from __future__ import annotations

import torch
from torch import Tensor


def laplacian(x: Tensor, scale: float = 1.0) -> Tensor:
    """scale · L x for (C, R0, R1, R2) x, L the zero-flux 7-point graph Laplacian."""
    out = torch.zeros_like(x)
    for dim in (1, 2, 3):
        n = x.shape[dim]
        diff = x.narrow(dim, 1, n - 1) - x.narrow(dim, 0, n - 1)  # forward differences
        out.narrow(dim, 0, n - 1).add_(diff)
        out.narrow(dim, 1, n - 1).sub_(diff)
    return out.mul_(scale) if scale != 1.0 else out


def bilaplacian(x: Tensor, scale: float) -> Tensor:
    """scale · L(L x)."""
    return laplacian(laplacian(x), scale)


def dot_channels(a: Tensor, b: Tensor) -> Tensor:
    """Per-channel Σ a·b, float64, shape (C,)."""
    return (a * b).flatten(1).sum(1, dtype=torch.float64)


def update_solution(
    x: Tensor, r: Tensor, p: Tensor, q: Tensor, dinv: Tensor, alpha: Tensor
) -> Tensor:
    """x += α p; r −= α q (in place); return per-channel Σ r·D⁻¹r."""
    a = alpha.to(x.dtype).view(-1, 1, 1, 1)
    x.add_(a * p)
    r.sub_(a * q)
    return (r * r * dinv).flatten(1).sum(1, dtype=torch.float64)


def update_direction(p: Tensor, r: Tensor, dinv: Tensor, beta: Tensor) -> None:
    """p = D⁻¹ r + β p (in place)."""
    p.mul_(beta.to(p.dtype).view(-1, 1, 1, 1)).add_(dinv * r)


def precondition(r: Tensor, dinv: Tensor, out: Tensor) -> Tensor:
    """out = D⁻¹ r; return per-channel Σ r·out."""
    torch.mul(r, dinv, out=out)
    return dot_channels(r, out)
