"""Pose-novelty gate: trust the pose-dependent outputs only where the pose features look like training's.

A trained decoder extrapolates freely: at a pose far from every training pose its residuals and
normals can be worse than none. Per subject, a :class:`NoveltyReference` keeps, for up to
``max_frames`` training poses, each point's pose feature z (the U-Nets' pixel-aligned feature) and the
decoder's outputs there (residual r and normal n, local frame, unscaled). At a new pose, a point's
novelty is

    ρ = ‖z − z_nearest‖ / spacing,    spacing = median over training frames of the leave-one-out
                                                nearest-neighbour distance of that point's z,

so ρ ≈ 1 is as new as one training frame is to the others. The gate γ falls smoothly from 1 at
ρ ≤ ``low`` to 0 at ρ ≥ ``high``, and the outputs become fallback + γ·(output − fallback), where the
fallback is the nearest training frame's output at that point (``nearest``), the mean over training
frames (``mean``), or the output itself clamped, per point and local-frame component, to the range
the training frames spanned there (``range``: a new pose keeps its pose-dependent output where
training saw such values and loses only what lies beyond them). Inside the training distribution
(γ = 1) the model is unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from fite._util.checks import check_shape
from fite._util.tensors import dataclass_to
from fite.errors import ConfigError

__all__ = ["NoveltyReference", "FALLBACKS", "build_reference", "select_frames", "gate_weights",
           "gated_outputs"]

FALLBACKS = ("nearest", "mean", "range", "base")


@dataclass(frozen=True)
class NoveltyReference:
    """One subject's training-pose statistics (float32, the model's device).

    Attributes:
        z: (T, N, C) pose features at T training poses.
        residual: (T, N, 3) decoder residuals r there (local frame, before residual_scaling).
        normal: (T, N, 3) decoder normals n there (local frame, unnormalised).
        spacing: (N,) median leave-one-out nearest-neighbour distance of each point's z over the T
            frames (positive).
    """

    z: Tensor
    residual: Tensor
    normal: Tensor
    spacing: Tensor

    @property
    def num_frames(self) -> int:
        return int(self.z.shape[0])

    def to(self, device: torch.device | str) -> NoveltyReference:
        return dataclass_to(self, device)


def select_frames(poses: Tensor, max_frames: int) -> Tensor:
    """(≤ max_frames,) int64 indices of poses spread over the set: farthest-point sampling from frame 0.

    The distance of two poses is the sum over non-root joints of their rotations' geodesic angles.
    """
    from fite.body.rotations import axis_angle_to_matrix, geodesic_angle

    T = poses.shape[0]
    if T <= max_frames:
        return torch.arange(T)
    R = axis_angle_to_matrix(poses.double()[:, 1:])  # (T, J-1, 3, 3)
    chosen = [0]
    dist = geodesic_angle(R, R[0:1].expand_as(R)).sum(1)
    for _ in range(max_frames - 1):
        k = int(dist.argmax())
        chosen.append(k)
        dist = torch.minimum(dist, geodesic_angle(R, R[k:k + 1].expand_as(R)).sum(1))
    return torch.tensor(sorted(chosen))


def _leave_one_out_spacing(z: Tensor) -> Tensor:
    """(T, N, C) → (N,) median over frames of each frame's distance to its nearest other frame."""
    T = z.shape[0]
    if T < 2:
        raise ConfigError("novelty gate: the reference needs at least 2 training poses; "
                          "set novelty_gate=false for a subject with one frame")
    zt = z.transpose(0, 1)  # (N, T, C)
    d = torch.cdist(zt, zt)  # (N, T, T)
    d.diagonal(dim1=1, dim2=2).fill_(float("inf"))
    return torch.quantile(d.amin(2), 0.5, dim=1).clamp_min(1e-8)


@torch.no_grad()
def build_reference(model, g: Tensor, sd, poses: Tensor, *, max_frames: int = 64,
                    batch_size: int = 4) -> NoveltyReference:
    """The reference of subject ``sd`` from training ``poses`` (T, J, 3), at most ``max_frames`` of them.

    Args:
        model: the trained AvatarModel (eval mode is set here).
        g: (C_geom, N) the subject's geometric features.
        sd: the subject's SubjectData.
        poses: (T, J, 3) float training poses of the subject (T ≥ 2).
        max_frames: the largest number of poses kept (farthest-point sampled).
        batch_size: poses per forward.
    """
    check_shape("poses", poses, f"T {sd.body.num_joints} 3", where="build_reference", kind="float")
    model.eval()
    dev = next(model.parameters()).device
    sd, g = sd.to(dev), g.to(dev)
    poses = poses[select_frames(poses, max_frames)].float().to(dev)
    zs, rs, ns = [], [], []
    for i in range(0, len(poses), batch_size):
        pose = poses[i:i + batch_size]
        B = len(pose)
        posmaps = sd.posmap.posmaps(pose)
        z = model.pose_features(posmaps, sd.grid[None].expand(B, -1, -1, -1))  # (B, C, N)
        r, n = model.decode(z, g[None].expand(B, -1, -1), sd.points[None].expand(B, -1, -1))
        zs.append(z.transpose(1, 2))
        rs.append(r)
        ns.append(n)
    z = torch.cat(zs)
    return NoveltyReference(z, torch.cat(rs), torch.cat(ns), _leave_one_out_spacing(z))


def gate_weights(z: Tensor, ref: NoveltyReference, low: float, high: float) -> tuple[Tensor, Tensor, Tensor]:
    """Novelty, gate and nearest training frame of every point.

    Args:
        z: (B, N, C) pose features at the new poses.
        ref: the subject's reference.
        low, high: novelty at which the gate starts to close and is closed (0 < low < high).

    Returns:
        rho (B, N) novelty, gamma (B, N) in [0, 1], nearest (B, N) int64 frame index into ``ref``.
    """
    d = torch.cdist(z.transpose(0, 1), ref.z.transpose(0, 1))  # (N, B, T)
    dmin, nearest = d.min(2)
    rho = (dmin / ref.spacing[:, None]).T  # (B, N)
    t = ((high - rho) / (high - low)).clamp(0.0, 1.0)
    return rho, t * t * (3 - 2 * t), nearest.T


def gated_outputs(r: Tensor, n: Tensor, z: Tensor, ref: NoveltyReference, *, low: float, high: float,
                  fallback: str = "nearest") -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Blend decoder outputs (B, N, 3) towards the training fallback where the pose is new.

    Returns:
        r, n (B, N, 3) gated outputs, rho (B, N) novelty and gamma (B, N) gate.
    """
    if fallback not in FALLBACKS:
        raise ConfigError(f"novelty gate: fallback {fallback!r}; expected one of {', '.join(FALLBACKS)}")
    rho, gamma, nearest = gate_weights(z, ref, low, high)
    if fallback == "nearest":
        cols = torch.arange(z.shape[1], device=z.device).expand_as(nearest)
        r_fb, n_fb = ref.residual[nearest, cols], ref.normal[nearest, cols]
    elif fallback == "mean":
        r_fb, n_fb = ref.residual.mean(0).expand_as(r), ref.normal.mean(0).expand_as(n)
    elif fallback == "base":  # no pose-dependent residual: the point stays on the (corrected) template
        r_fb, n_fb = torch.zeros_like(r), ref.normal.mean(0).expand_as(n)
    else:
        r_fb = torch.maximum(torch.minimum(r, ref.residual.amax(0)), ref.residual.amin(0))
        n_fb = torch.maximum(torch.minimum(n, ref.normal.amax(0)), ref.normal.amin(0))
    w = gamma[..., None]
    return r_fb + w * (r - r_fb), n_fb + w * (n - n_fb), rho, gamma
