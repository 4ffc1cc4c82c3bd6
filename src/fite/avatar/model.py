"""The point avatar: per-subject canonical repository, local transformations and the forward (§4.3, §4.5).

``SubjectData`` is what is fixed per subject (template points, weights, the inverse Da-pose blended
transforms, the points' projections and the posmap rasterisation). ``AvatarModel`` holds the networks
shared by every subject (one U-Net per view, decoder D, corrector C); the per-subject, per-point
geometric features live beside it in ``GeomFeatures`` (auto-decoded, method §4.3).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fite._util.checks import check_shape
from fite._util.tensors import dataclass_to
from fite.avatar.config import AvatarConfig
from fite.avatar.decoder import Corrector, ShapeDecoder
from fite.avatar.novelty import NoveltyReference, gated_outputs
from fite.avatar.unet import PoseUNet, sample_features
from fite.body import SkinnedBody, blend_transforms, forward_kinematics, invert_transforms
from fite.posmap import PUBLISHED_VIEWS, PosmapFraming, PosmapTemplate

__all__ = ["SubjectData", "AvatarModel", "AvatarOutput", "GeomFeatures", "local_transforms",
           "build_subject_data", "prepare_inputs"]


@dataclass(frozen=True)
class SubjectData:
    """One subject's canonical repository (method §4.3), canonical frame, metres, float32.

    Attributes:
        name: subject name.
        points: (N, 3) template points p (``verts_downsampled``).
        normals: (N, 3) their unit normals.
        weights: (N, J) their skinning weights.
        tc_inv: (N, 4, 4) inverses of the Da-pose blended transforms Σ_j w_j A_j(θ_c).
        grid: (K, N, 2) projections of the points into the K views (grid_sample coordinates).
        posmap: the subject's posmap template (mesh rasterised once).
        body: the subject's body.
        novelty: the training-pose reference of the novelty gate (None until attached).
    """

    name: str
    points: Tensor
    normals: Tensor
    weights: Tensor
    tc_inv: Tensor
    grid: Tensor
    posmap: PosmapTemplate
    body: SkinnedBody
    novelty: NoveltyReference | None = None

    def to(self, device: torch.device | str) -> SubjectData:
        """Every tensor (points, posmap template, body, novelty reference) on ``device``; ``self`` when
        they are there already."""
        if self.points.device == torch.device(device):
            return self
        return dataclasses.replace(dataclass_to(self, device), posmap=self.posmap.to(device),
                                   body=self.body.to(device),
                                   novelty=None if self.novelty is None else self.novelty.to(device))

    def inputs(self, pose: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(B, J, 3) poses → posmaps (B, K, 3, H, W), projections (B, K, N, 2), template points (B, N, 3)
        and local transforms (B, N, 4, 4), float32."""
        B = pose.shape[0]
        return (self.posmap.posmaps(pose.float()), self.grid[None].expand(B, -1, -1, -1),
                self.points[None].expand(B, -1, -1), local_transforms(self, pose))

    def base(self, pose: Tensor) -> tuple[Tensor, Tensor]:
        """The published "base" output: template points LBS-posed, no corrector, no residual (§4.5).

        Returns points (B, N, 3) and unit normals normalize(R · normals_downsampled) (B, N, 3).
        """
        M = local_transforms(self, pose)
        x = (M[..., :3, :3] @ self.points[..., None])[..., 0] + M[..., :3, 3]
        return x, self.posed_normals(M)

    def posed_normals(self, M: Tensor) -> Tensor:
        """Unit template normals rotated by the local transforms M (B, N, 4, 4) → (B, N, 3)."""
        return F.normalize((M[..., :3, :3] @ self.normals[..., None])[..., 0], dim=-1)


def build_subject_data(name: str, body: SkinnedBody, verts_mesh: Tensor, faces_mesh: Tensor,
                       weights_mesh: Tensor, points: Tensor, normals: Tensor, weights: Tensor, *,
                       size: int, leg_angle_deg: float = 15.0,
                       framing: PosmapFraming | None = None) -> SubjectData:
    """Rasterise the template mesh once, project its points, invert the Da-pose transforms.

    Args:
        name: subject name.
        body: the subject's body.
        verts_mesh, faces_mesh, weights_mesh: (V, 3), (F, 3) int64, (V, J) template mesh.
        points, normals, weights: (N, 3), (N, 3), (N, J) template points.
        size: posmap size.
        leg_angle_deg: canonical hip spread.
        framing: the posmap views' placement (None: fitted to the template, ``frame_template``).
    """
    dims = check_shape("points", points, "N 3", where=name, kind="float")
    check_shape("weights", weights, f"N {body.num_joints}", dims=dims, where=name, kind="float")
    pm = PosmapTemplate.build(verts_mesh.double(), faces_mesh.long(), weights_mesh.double(), body,
                              size=size, views=PUBLISHED_VIEWS, framing=framing, leg_angle_deg=leg_angle_deg)
    pose_c = body.canonical_pose(leg_angle_deg).double()
    A_c = forward_kinematics(pose_c[None], body.joints.double(), body.parents).A[0]  # (J, 4, 4)
    tc_inv = invert_transforms(blend_transforms(weights.double(), A_c))  # (N, 4, 4)
    grid = pm.project(points.double()).float()  # (K, N, 2)
    n = F.normalize(normals.double(), dim=-1)
    return SubjectData(name, points.float(), n.float(), weights.float(), tc_inv.float(), grid, pm,
                       body)


def local_transforms(sd: SubjectData, pose: Tensor) -> Tensor:
    """Per-point transforms M = (Σ w A(θ)) · (Σ w A(θ_c))⁻¹ (method §4.5: blended, not relative).

    Args:
        sd: the subject.
        pose: (B, J, 3) float full poses, root orientation included.

    Returns:
        (B, N, 4, 4) float32; M[..., :3, :3] is the local rotation R_k (not orthonormal).
    """
    check_shape("pose", pose, f"B {sd.body.num_joints} 3", where="local_transforms", kind="float")
    A = forward_kinematics(pose.double(), sd.body.joints.double(), sd.body.parents).A  # (B, J, 4, 4)
    Tp = blend_transforms(sd.weights, A.float())  # (B, N, 4, 4)
    return Tp @ sd.tc_inv


class GeomFeatures(nn.Module):
    """Auto-decoded geometric features, (S, C, *shape), one slice per subject (method §4.3): per point,
    (S, C, N), for FITE; a feature map, (S, C, H, W), for POP."""

    def __init__(self, num_subjects: int, channels: int, shape: int | Sequence[int], *, std: float = 0.01,
                 generator: torch.Generator | None = None) -> None:
        super().__init__()
        dims = (shape,) if isinstance(shape, int) else tuple(shape)
        init = torch.randn(num_subjects, channels, *dims, generator=generator) * std
        self.g = nn.Parameter(init)

    def forward(self, subject_ids: Tensor) -> Tensor:
        """(B,) int64 → (B, C, *shape) features."""
        return self.g[subject_ids]


@dataclass(frozen=True)
class AvatarOutput:
    """Forward results, posed frame without translation (metres).

    Attributes:
        x: (B, N, 3) final points x̄ + s·R r.
        n: (B, N, 3) unit normals normalize(R n).
        x_base: (B, N, 3) LBS-posed corrected template points x̄.
        residual: (B, N, 3) rotated scaled residual s·R r (what the residual regulariser sees).
        delta: (B, N, 3) scaled corrector offsets (zeros without the corrector).
        novelty: (B, N) pose novelty of each point (:mod:`fite.avatar.novelty`), None without a gate.
        gate: (B, N) the gate applied to the pose-dependent outputs, None without one.
    """

    x: Tensor
    n: Tensor
    x_base: Tensor
    residual: Tensor
    delta: Tensor
    novelty: Tensor | None = None
    gate: Tensor | None = None


class AvatarModel(nn.Module):
    """The shared networks: K pose U-Nets, decoder D and corrector C (method §4.4).

    Args:
        cfg: the avatar config (sizes, widths, wiring, scalings).
        num_views: posmap views (4).
    """

    def __init__(self, cfg: AvatarConfig, num_views: int = len(PUBLISHED_VIEWS)) -> None:
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        c_view = cfg.c_pose // num_views
        self.unets = nn.ModuleList(
            PoseUNet(cfg.posmap_size, c_view, nf=cfg.nf, up_mode=cfg.up_mode, wiring=cfg.unet_wiring,
                     use_dropout=cfg.use_dropout)
            for _ in range(num_views)
        )
        self.decoder = ShapeDecoder(c_view * num_views + cfg.c_geom + 3, cfg.hidden)
        self.corrector = Corrector(cfg.c_geom, cfg.corrector_hidden)

    def pose_features(self, posmaps: Tensor, grid: Tensor) -> Tensor:
        """(B, K, 3, H, W) posmaps, (B, K, N, 2) projections → (B, c_pose, N) pose features."""
        maps = torch.stack([u(posmaps[:, k]) for k, u in enumerate(self.unets)], dim=1)
        return sample_features(maps, grid)  # (B, K·C, N)

    def decode(self, z: Tensor, g: Tensor, p: Tensor) -> tuple[Tensor, Tensor]:
        """Decoder D per point: (B, c_pose, N) z, (B, C_geom, N) g, (B, N, 3) p → r, n (B, N, 3).

        The decoder sees the uncorrected point p, not p + δ (method §4.5 / §6.1.6).
        """
        B, N = p.shape[:2]
        rows = torch.cat([z.transpose(1, 2).reshape(B * N, -1), g.transpose(1, 2).reshape(B * N, -1),
                          p.reshape(B * N, 3)], dim=1)
        r, n = self.decoder(rows)
        return r.view(B, N, 3), n.view(B, N, 3)

    def forward(self, posmaps: Tensor, grid: Tensor, g: Tensor, p: Tensor, M: Tensor, *,
                reference: NoveltyReference | None = None) -> AvatarOutput:
        """The forward of method §4.5.

        Args:
            posmaps: (B, K, 3, H, W) posmaps (root orientation removed).
            grid: (B, K, N, 2) projections of the canonical points.
            g: (B, C_geom, N) geometric features of each item's subject.
            p: (B, N, 3) canonical template points.
            M: (B, N, 4, 4) local transforms (:func:`local_transforms`).
            reference: the training-pose reference of the items' one subject: gate the residuals and
                normals by pose novelty (``cfg.novelty_low`` / ``novelty_high`` / ``novelty_fallback``).
        """
        B, N = p.shape[:2]
        cfg = self.cfg
        if cfg.predeform:
            g_rows = g.transpose(1, 2).reshape(B * N, -1)  # (BN, C_geom)
            delta = cfg.predeform_scaling * self.corrector(g_rows).view(B, N, 3)
        else:
            delta = p.new_zeros(B, N, 3)
        R = M[..., :3, :3]  # (B, N, 3, 3)
        x_base = (R @ (p + delta)[..., None])[..., 0] + M[..., :3, 3]
        z = self.pose_features(posmaps, grid)  # (B, c_pose, N)
        r, n = self.decode(z, g, p)
        rho = gamma = None
        if reference is not None:
            r, n, rho, gamma = gated_outputs(r, n, z.transpose(1, 2), reference, low=cfg.novelty_low,
                                             high=cfg.novelty_high, fallback=cfg.novelty_fallback)
        residual = cfg.residual_scaling * (R @ r[..., None])[..., 0]  # scaling after rotation
        n_hat = F.normalize((R @ n[..., None])[..., 0], dim=-1)
        return AvatarOutput(x_base + residual, n_hat, x_base, residual, delta, rho, gamma)


def prepare_inputs(subjects: Sequence[SubjectData], subject_ids: Sequence[int], poses: Tensor
                   ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Network inputs of a mixed-subject batch: each item's ``subjects[id].inputs(pose)``, stacked.

    Args:
        subjects: all subjects' data (same N and K); FITE's SubjectData or POP's PopSubjectData.
        subject_ids: (B,) the subject of each item.
        poses: (B, J, 3) float poses (each item's own body's joints).

    Returns:
        posmaps (B, K, 3, H, W), grid (B, K, N, 2), p (B, N, 3), M (B, N, 4, 4), float32.
    """
    items = []
    with torch.no_grad():
        for s, pose in zip(subject_ids, poses, strict=True):
            items.append([t[0] for t in subjects[int(s)].inputs(pose[None])])
    return tuple(torch.stack(ts) for ts in zip(*items, strict=True))  # type: ignore[return-value]


def base_output(sd: SubjectData, pose: Tensor) -> tuple[Tensor, Tensor]:
    """The subject's "base" output at (B, J, 3) poses: points (B, N, 3) and unit normals (B, N, 3)
    (FITE: the LBS-posed template; POP: the LBS-posed body at its query pixels)."""
    return sd.base(pose)
