"""Per-pose posmaps as a gather of the posed template vertices (method §4.1, §4.5), in torch.

The published posmap of a frame is the canonical template drawn with each vertex coloured by its
posed position: unposed with the canonical (Da-pose) blended transform, reposed with the frame's pose
with the root orientation removed, no translation and no pose blend shapes. Since the drawing is
fixed per subject (:class:`fite.posmap.PosmapRaster`), a posmap is Σ_k bary_k · x_d[vertex_k] per
covered pixel: a differentiable gather that runs on the device its inputs are on.
:class:`PosmapTemplate` caches what is fixed per subject (raster, framing, unposed vertices) so the
data loader only runs forward LBS and the gather per frame.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from fite._util.checks import check_finite, check_shape
from fite._util.tensors import dataclass_to
from fite.body.kinematics import forward_kinematics, unskin_points
from fite.body.skinned_body import SkinnedBody
from fite.posmap.raster import PosmapRaster, rasterize_template
from fite.posmap.views import (
    PUBLISHED_VIEWS,
    PosmapFraming,
    PosmapView,
    frame_template,
    project_points,
)

__all__ = [
    "unpose_template",
    "lbs_basis",
    "repose_template",
    "template_posed_vertices",
    "gather_posmaps",
    "PosmapTemplate",
]


def unpose_template(
    v_c: Tensor, w: Tensor, body: SkinnedBody, *, leg_angle_deg: float = 15.0
) -> Tensor:
    """Canonical template vertices back to the body's rest pose (method §4.5: T_c⁻¹ x_c).

    Uses the blended transform Σ_j w_j A_j(θ_c), θ_c = ``body.canonical_pose(leg_angle_deg)``,
    inverted in float64.

    Args:
        v_c: (V, 3) float canonical vertices, metres.
        w: (V, J) float their skinning weights, rows summing to 1.
        body: the subject's body (joints, parents, T-pose).

    Returns:
        x_t: (V, 3) rest-pose vertices, v_c's dtype and device.
    """
    dims = check_shape("v_c", v_c, "V 3", where="unpose_template", kind="float")
    check_shape("w", w, "V J", dims=dims, where="unpose_template", kind="float")
    pose_c = body.canonical_pose(leg_angle_deg).to(device=v_c.device, dtype=torch.float64)
    joints = body.joints.to(device=v_c.device, dtype=torch.float64)
    A = forward_kinematics(pose_c[None], joints, body.parents).A[0]  # (J, 4, 4)
    x_t = unskin_points(v_c.to(torch.float64), w.to(torch.float64), A)
    return x_t.to(v_c.dtype)


def lbs_basis(x_t: Tensor, w: Tensor) -> Tensor:
    """Pose-independent LBS factor Φ[v, 4j + k] = w[v, j] · [x_t; 1][v, k], so x_d = Φ · A'.

    Linear blend skinning is linear in the bone transforms, so one (V, 4J) × (4J, 3) matmul per
    pose replaces blending J 4×4 matrices per vertex (no (B, V, 4, 4) intermediate).

    Args:
        x_t: (V, 3) float rest-pose vertices.
        w: (V, J) float skinning weights.

    Returns:
        (V, 4J) x_t's dtype and device.
    """
    x_h = torch.cat([x_t, torch.ones_like(x_t[:, :1])], dim=1)  # (V, 4)
    return (w.to(x_t.dtype)[:, :, None] * x_h[:, None, :]).reshape(len(x_t), -1)


def _repose_basis(basis: Tensor, body: SkinnedBody, pose: Tensor, remove_root: bool) -> Tensor:
    """(V, 4J) basis, (B, J, 3) pose → (B, V, 3) posed vertices."""
    pose = pose.to(device=basis.device, dtype=basis.dtype)
    if remove_root:
        root = body.tpose[0].to(device=basis.device, dtype=basis.dtype)
        pose = torch.cat([root.expand(pose.shape[0], 1, 3), pose[:, 1:]], dim=1)
    joints = body.joints.to(device=basis.device, dtype=basis.dtype)
    A = forward_kinematics(pose, joints, body.parents).A  # (B, J, 4, 4)
    B = A.shape[0]
    A_t = A[:, :, :3, :].permute(1, 3, 0, 2).reshape(-1, 3 * B)  # (4J, 3B): [4j + k, 3b + i]
    # One (V, 4J) @ (4J, 3B) product: a batched matmul would first expand basis to (B, V, 4J).
    return (basis @ A_t).view(-1, B, 3).transpose(0, 1).contiguous()  # (B, V, 3)


def repose_template(
    x_t: Tensor, w: Tensor, body: SkinnedBody, pose: Tensor, *, remove_root: bool = True
) -> Tensor:
    """Pose rest-pose template vertices with LBS (method §4.5, no translation).

    ``remove_root`` replaces the root rotation by the canonical pose's (zero for SMPL, Anny and the
    test bodies), so the posmaps do not depend on the global orientation (method §1.3).

    Args:
        x_t: (V, 3) float rest-pose vertices (:func:`unpose_template`).
        w: (V, J) float skinning weights.
        body: the subject's body.
        pose: (B, J, 3) float axis-angle poses relative to the rest pose, root first.

    Returns:
        x_d: (B, V, 3) posed vertices, x_t's dtype and device.
    """
    dims = check_shape("x_t", x_t, "V 3", where="repose_template", kind="float")
    check_shape("w", w, "V J", dims=dims, where="repose_template", kind="float")
    check_shape("pose", pose, "B J 3", dims=dims, where="repose_template", kind="float")
    return _repose_basis(lbs_basis(x_t, w), body, pose, remove_root)


def template_posed_vertices(
    v_c: Tensor,
    w: Tensor,
    body: SkinnedBody,
    pose: Tensor,
    *,
    leg_angle_deg: float = 15.0,
    remove_root: bool = True,
) -> Tensor:
    """The posmap colours of method §4.1: canonical vertices unposed, then reposed at ``pose``.

    Args:
        v_c: (V, 3) float canonical template vertices, metres.
        w: (V, J) float their skinning weights.
        body: the subject's body.
        pose: (B, J, 3) float poses relative to the rest pose.
        leg_angle_deg: the canonical pose's hip spread (method §1.2).
        remove_root: replace the root rotation by the canonical one (method §4.1).

    Returns:
        x_d: (B, V, 3) posed vertices, v_c's dtype and device.
    """
    x_t = unpose_template(v_c, w, body, leg_angle_deg=leg_angle_deg)
    return repose_template(x_t, w, body, pose, remove_root=remove_root)


def gather_posmaps(
    raster: PosmapRaster, posed_vertices: Tensor, *, out: Tensor | None = None
) -> Tensor:
    """Posmaps of posed template vertices: barycentric gather at the fixed rasterisation.

    Args:
        raster: the template's rasterisation, on posed_vertices' device.
        posed_vertices: (B, V, 3) float posed positions of the template's vertices, metres.
        out: optional (B, K, 3, H, W) buffer, contiguous, posed_vertices' dtype and device, whose
            background pixels are zero (a buffer this function filled before qualifies: the
            covered pixels are the same for every pose). Saves allocating and zeroing a new one.

    Returns:
        (B, K, 3, H, W) posmaps (xyz channels, raw metres; background 0; the coverage mask is
        ``raster.mask``), posed_vertices' dtype and device; differentiable in posed_vertices.
    """
    check_shape("posed_vertices", posed_vertices, "B V 3", where="gather_posmaps", kind="float")
    B = posed_vertices.shape[0]
    K, (H, W) = raster.num_views, raster.size
    flat = posed_vertices.reshape(B, -1)  # (B, 3V)
    src, wts = raster.source_index, raster.source_weight.to(posed_vertices.dtype)
    if out is None:
        out = posed_vertices.new_zeros(B, K, 3, H, W)
    else:
        check_shape("out", out, f"{B} {K} 3 {H} {W}", where="gather_posmaps", kind="float")
    target = out.view(B, -1)
    if torch.is_grad_enabled() and posed_vertices.requires_grad:
        vals = flat.index_select(1, src[0]) * wts[0] + flat.index_select(1, src[1]) * wts[1]
        vals = vals + flat.index_select(1, src[2]) * wts[2]  # (B, 3P) channel-major
        target.index_copy_(1, raster.target_index, vals)
        return out
    # Without autograd: one pose at a time, in place, so the (3P,) temporaries stay in cache
    # (measured 5-10× faster at B = 16, 256² on a CPU than the batched form).
    vals = torch.empty_like(src[0], dtype=flat.dtype)
    tmp = torch.empty_like(vals)
    for b in range(B):
        torch.index_select(flat[b], 0, src[0], out=vals).mul_(wts[0])
        for i in (1, 2):
            vals.addcmul_(torch.index_select(flat[b], 0, src[i], out=tmp), wts[i])
        target[b].index_copy_(0, raster.target_index, vals)
    return out


@dataclass(frozen=True)
class PosmapTemplate:
    """What is fixed per subject for its posmaps; :meth:`posmaps` runs per frame.

    Attributes:
        views: the K posmap views.
        framing: the subject's framing.
        raster: the one-time rasterisation of the canonical template.
        x_t: (V, 3) float32 template vertices unposed to the rest pose.
        weights: (V, J) float32 their skinning weights.
        basis: (V, 4J) float32 :func:`lbs_basis` of x_t and weights.
        body: the subject's body (skeleton and T-pose).
    """

    views: tuple[PosmapView, ...]
    framing: PosmapFraming
    raster: PosmapRaster
    x_t: Tensor
    weights: Tensor
    basis: Tensor
    body: SkinnedBody

    @classmethod
    def build(
        cls,
        v_c: Tensor,
        faces: Tensor,
        w: Tensor,
        body: SkinnedBody,
        *,
        size: int | Sequence[int] = 256,
        views: Sequence[PosmapView] = PUBLISHED_VIEWS,
        framing: PosmapFraming | None = None,
        leg_angle_deg: float = 15.0,
    ) -> PosmapTemplate:
        """Frame (unless ``framing`` is given), rasterise and unpose a canonical template (V, 3)."""
        check_finite("v_c", v_c, where="PosmapTemplate.build")
        views = tuple(views)
        framing = frame_template(v_c, views) if framing is None else framing.validate()
        raster = rasterize_template(v_c, faces, views, framing, size).to(v_c.device)
        x_t = unpose_template(v_c, w, body, leg_angle_deg=leg_angle_deg)
        x_t, w = x_t.float(), w.float()
        return cls(views, framing, raster, x_t, w, lbs_basis(x_t, w), body)

    def to(self, device=None, dtype=None) -> PosmapTemplate:
        moved = dataclass_to(self, device, dtype)
        changes = {"raster": self.raster.to(device), "body": self.body.to(device)}
        return dataclasses.replace(moved, **changes)

    def posed_vertices(self, pose: Tensor, *, remove_root: bool = True) -> Tensor:
        """(B, J, 3) poses → (B, V, 3) posed template vertices (method §4.5)."""
        check_shape("pose", pose, f"B {self.body.num_joints} 3", where="PosmapTemplate", kind="float")
        return _repose_basis(self.basis, self.body, pose, remove_root)

    def posmaps(self, pose: Tensor, *, out: Tensor | None = None) -> Tensor:
        """(B, J, 3) poses → (B, K, 3, H, W) posmaps, root orientation removed (method §4.1)."""
        return gather_posmaps(self.raster, self.posed_vertices(pose), out=out)

    def project(self, points_c: Tensor) -> Tensor:
        """(..., N, 3) canonical points → (..., K, N, 2) grid_sample coordinates (method §4.3)."""
        return project_points(points_c, self.views, self.framing)
