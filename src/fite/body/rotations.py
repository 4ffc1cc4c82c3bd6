"""Rotation conversions in torch (column vectors, right-handed), any leading dims, differentiable.

Axis-angle vectors follow SMPL: direction = axis, norm = angle in radians.
"""

from __future__ import annotations

import torch
from torch import Tensor


def skew(v: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices [v]x."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def axis_angle_to_matrix(aa: Tensor) -> Tensor:
    """Rodrigues' formula, (..., 3) -> (..., 3, 3); Taylor series near zero keeps gradients finite."""
    theta2 = (aa * aa).sum(-1)
    small = theta2 < (1e-12 if aa.dtype == torch.float64 else 1e-6)
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = safe2.sqrt()
    a = torch.where(small, 1 - theta2 / 6 + theta2 * theta2 / 120, torch.sin(theta) / theta)
    b = torch.where(
        small, 0.5 - theta2 / 24 + theta2 * theta2 / 720, (1 - torch.cos(theta)) / safe2
    )
    K = skew(aa)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand(K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z), w >= 0.

    Uses the best-conditioned of the four Shepperd candidates per matrix.
    """
    m = R
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    cand = torch.stack(
        [
            torch.stack(
                [
                    1 + tr,
                    m[..., 2, 1] - m[..., 1, 2],
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 1, 0] - m[..., 0, 1],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 2, 1] - m[..., 1, 2],
                    1 + m00 - m11 - m22,
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 0, 1] + m[..., 1, 0],
                    1 - m00 + m11 - m22,
                    m[..., 1, 2] + m[..., 2, 1],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 1, 0] - m[..., 0, 1],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 - m00 - m11 + m22,
                ],
                -1,
            ),
        ],
        dim=-2,
    )  # (..., 4, 4): row k is 4 q_k q (up to scale), largest for the largest |q_k|
    diag = torch.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = diag.argmax(-1)
    q = torch.gather(cand, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_axis_angle(q: Tensor) -> Tensor:
    """(..., 4) unit quaternions (w, x, y, z) -> (..., 3) axis-angle with angle in [0, pi]."""
    q = torch.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = v.norm(dim=-1)
    angle = 2 * torch.atan2(s, q[..., 0])
    small = s < 1e-8
    scale = torch.where(
        small, 2 / q[..., 0].clamp_min(1e-12), angle / torch.where(small, torch.ones_like(s), s)
    )
    return v * scale[..., None]


def matrix_to_axis_angle(R: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 3) axis-angle, angle in [0, pi]."""
    return quaternion_to_axis_angle(matrix_to_quaternion(R))


def geodesic_angle(R1: Tensor, R2: Tensor) -> Tensor:
    """Angle in radians of the rotation R1^T R2, (..., 3, 3) x2 -> (...), accurate near 0 and pi."""
    return matrix_to_axis_angle(R1.transpose(-1, -2) @ R2).norm(dim=-1)


def rotation_about_axis(axis: Tensor, angle: Tensor | float) -> Tensor:
    """Rotation matrix about a (3,) axis (normalised here) by ``angle`` radians."""
    axis = axis / axis.norm()
    return axis_angle_to_matrix(axis * torch.as_tensor(angle, dtype=axis.dtype, device=axis.device))


def rotation_between(a: Tensor, b: Tensor) -> Tensor:
    """Smallest rotation taking direction a to direction b, (..., 3) x2 -> (..., 3, 3).

    For opposite vectors it rotates by pi about an axis perpendicular to a.
    """
    a = a / a.norm(dim=-1, keepdim=True)
    b = b / b.norm(dim=-1, keepdim=True)
    axis = torch.linalg.cross(a, b)
    s = axis.norm(dim=-1)
    c = (a * b).sum(-1)
    angle = torch.atan2(s, c)
    # Fallback axis for (anti)parallel vectors: a x e, with e the least-aligned basis vector.
    e = torch.eye(3, dtype=a.dtype, device=a.device)[a.abs().argmin(-1)]
    alt = torch.linalg.cross(a, e)
    alt = alt / alt.norm(dim=-1, keepdim=True)
    tiny = s < 1e-9
    axis = torch.where(
        tiny[..., None], alt, axis / torch.where(tiny, torch.ones_like(s), s)[..., None]
    )
    return axis_angle_to_matrix(axis * angle[..., None])
