"""Forward kinematics and linear blend skinning in torch: batched, differentiable, any J (method §1, §4.5).

Conventions (SMPL's): a pose is (B, J, 3) axis-angle of world-aligned local joint rotations, root
first; joint j rotates about its rest position in its parent's frame. ``A_j`` maps a rest-pose point
rigidly attached to bone j to its posed position: A_j = G_j · [I, −J_j], G_j the joint's world frame.
Vertices are never looped over in Python; the loop over joints walks the kinematic tree by depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from fite.body.rotations import axis_angle_to_matrix


@dataclass(frozen=True)
class Kinematics:
    """Result of forward kinematics.

    Attributes:
        A: (B, J, 4, 4) bone transforms relative to the rest pose (rest point -> posed point).
        G: (B, J, 4, 4) world frames of the joints (rotation, posed joint position).
        joints: (B, J, 3) posed joint positions.
    """

    A: Tensor
    G: Tensor
    joints: Tensor


def depth_levels(parents: Tensor | list[int]) -> list[Tensor]:
    """Group joints by tree depth so that FK runs one batched step per level; parents precede children."""
    par = [int(p) for p in (parents.tolist() if isinstance(parents, Tensor) else parents)]
    depth = [0] * len(par)
    for j, p in enumerate(par):
        if p >= j:
            raise ValueError(f"parents must precede children: joint {j} has parent {p}")
        depth[j] = 0 if p < 0 else depth[p] + 1
    levels = [[j for j, d in enumerate(depth) if d == k] for k in range(max(depth) + 1)]
    return [torch.tensor(lv, dtype=torch.long) for lv in levels]


def make_transform(R: Tensor, t: Tensor) -> Tensor:
    """(..., 3, 3), (..., 3) -> (..., 4, 4) homogeneous transforms."""
    top = torch.cat([R, t[..., None]], dim=-1)
    bottom = torch.zeros(*R.shape[:-2], 1, 4, dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], dim=-2)


def forward_kinematics(
    pose: Tensor,
    joints: Tensor,
    parents: Tensor | list[int],
    transl: Tensor | None = None,
    *,
    rotations: Tensor | None = None,
) -> Kinematics:
    """Posed joint frames and bone transforms.

    Args:
        pose: (B, J, 3) axis-angle local rotations (ignored if ``rotations`` is given).
        joints: (J, 3) or (B, J, 3) rest joint positions, metres.
        parents: (J,) parent index per joint, −1 for the root; parents precede children.
        transl: optional (B, 3) translation added to every transform.
        rotations: optional (B, J, 3, 3) local rotation matrices instead of ``pose``.

    Returns:
        Kinematics with A, G (B, J, 4, 4) and posed joints (B, J, 3), in pose's dtype/device.
    """
    R = axis_angle_to_matrix(pose) if rotations is None else rotations  # (B, J, 3, 3)
    B, J = R.shape[:2]
    joints = joints.to(R.dtype).expand(B, J, 3)
    par = parents if isinstance(parents, Tensor) else torch.tensor(parents, dtype=torch.long)
    par = par.to(torch.long).cpu()
    offsets = joints.clone()
    nonroot = par >= 0
    offsets[:, nonroot] = joints[:, nonroot] - joints[:, par[nonroot]]
    local = make_transform(R, offsets)  # (B, J, 4, 4)
    G = torch.empty_like(local)
    for level in depth_levels(par):
        lv = level.to(R.device)
        p = par[level]
        if bool((p < 0).all()):
            G[:, lv] = local[:, lv]
        else:
            G[:, lv] = G[:, p.to(R.device)] @ local[:, lv]
    if transl is not None:
        G = G.clone()
        G[..., :3, 3] = G[..., :3, 3] + transl.to(R.dtype)[:, None, :]
    posed_joints = G[..., :3, 3]
    # A_j = G_j · [I, −J_j]: subtract the rotated rest joint from the translation.
    rot_j = (G[..., :3, :3] @ joints[..., None])[..., 0]
    A = G.clone()
    A[..., :3, 3] = G[..., :3, 3] - rot_j
    return Kinematics(A=A, G=G, joints=posed_joints)


def blend_transforms(w: Tensor, A: Tensor) -> Tensor:
    """Per-point blended transforms T = Σ_j w_j A_j.

    Args:
        w: (..., N, J) skinning weights.
        A: (..., J, 4, 4) bone transforms (leading dims broadcast with w's).

    Returns:
        T: (..., N, 4, 4).
    """
    J = A.shape[-3]
    T = w @ A.reshape(*A.shape[:-3], J, 16)  # (..., N, 16)
    return T.reshape(*T.shape[:-1], 4, 4)


def apply_transforms(T: Tensor, x: Tensor) -> Tensor:
    """Apply (..., N, 4, 4) transforms to (..., N, 3) points."""
    return (T[..., :3, :3] @ x[..., None])[..., 0] + T[..., :3, 3]


def skin_points(x: Tensor, w: Tensor, A: Tensor) -> Tensor:
    """Forward LBS: x_d = (Σ_j w_j A_j) x.

    Args:
        x: (..., N, 3) rest (or source-pose) points, metres.
        w: (..., N, J) weights, rows summing to 1.
        A: (..., J, 4, 4) bone transforms.

    Returns:
        (..., N, 3) skinned points in x's dtype and device.
    """
    return apply_transforms(blend_transforms(w, A), x)


def invert_transforms(T: Tensor) -> Tensor:
    """Inverse of (..., 4, 4) affine transforms (the 3×3 part need not be orthonormal)."""
    Rinv = torch.linalg.inv(T[..., :3, :3])
    t = -(Rinv @ T[..., :3, 3:])[..., 0]
    return make_transform(Rinv, t)


def unskin_points(x_d: Tensor, w: Tensor, A: Tensor) -> Tensor:
    """Inverse LBS with known weights: x = (Σ_j w_j A_j)^-1 x_d.

    Args:
        x_d: (..., N, 3) posed points.
        w: (..., N, J) weights of the points' rest positions.
        A: (..., J, 4, 4) bone transforms.

    Returns:
        (..., N, 3) rest points.
    """
    T = blend_transforms(w, A)
    Rinv = torch.linalg.inv(T[..., :3, :3])
    return (Rinv @ (x_d - T[..., :3, 3])[..., None])[..., 0]
