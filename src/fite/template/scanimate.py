"""SCANimate (Saito et al., CVPR 2021) on fite's data: learned inverse and forward skinning with cycle
consistency, and a canonical signed distance conditioned on a locally weighted pose (method §7.3).

* **Inverse skinning** ``w_p(x_p, z_i)``: an MLP of a posed point and the frame's latent code; the
  blended transform T(x_p) = Σ_j w_p,j B_j takes the posed scan into canonical space,
  x_c = T⁻¹ x_p, its normals by Tᵀ (then normalised).
* **Forward skinning** ``w_c(x_c)``: an MLP of a canonical point; x̂_p = Σ_j w_c,j(x_c) B_j x_c.
* **Losses of the skinning phases**: both nets' weights at the body's vertices equal the body's own
  (posed vertices for ``w_p``, canonical ones for ``w_c``); at scan points, the weights of the nearest
  posed body vertex (a weak prior for the cloth); canonicalised scan edges keep their posed length and
  weights vary little along them; ``w_p`` is sparse (Σ_j w^p, p < 1); the latent codes stay small;
  from the second phase on, the cycle w_c(x_c(x_p)) = w_p(x_p) on scan points.
* **Canonical SDF** f(x_c, θ): an IGR MLP (Softplus, weight normalisation, a skip, geometric sphere
  initialisation) of the canonical point and the *local* pose: the joints' rotations (quaternion
  minus identity, root excluded) each scaled by the point's forward weights spread over the joints
  within ``n_traverse`` steps of the kinematic tree (a learned map, kept near that neighbourhood by
  the pose-map loss). Trained on the canonicalised scans with the skinning frozen: zero on the
  surface, gradient equal to the canonical normal, unit gradient (Eikonal) near the surface, around
  the body and in the box, positive on the box's faces.

The posed output of a pose is the zero level set of f at that pose (marching cubes in canonical space)
with its vertices moved by the forward skinning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F
from torch.nn.utils.parametrizations import weight_norm

from fite.body import SkinnedBody
from fite.body.rotations import axis_angle_to_matrix, matrix_to_quaternion

__all__ = ["ScanimateSettings", "SkinningMLP", "LocalPoseSDF", "ScanimateModel", "ScanimateFrame",
           "scanimate_frames", "root_free", "blend_transforms", "canonicalise", "pose_quaternions", "traverse_map",
           "ScanimateTraining", "schedule_factors", "skinning_losses", "sdf_losses", "posed_surface", "cycle_errors"]


@dataclass(frozen=True)
class ScanimateSettings:
    """SCANimate's settings; defaults are its published configuration (method §7.3)."""

    skin_width: int = 256
    skin_depth: int = 3
    latent_dim: int = 64
    sdf_width: int = 512
    sdf_depth: int = 4
    sdf_skip: int = 3
    softplus_beta: float = 100.0
    init_radius: float = 0.5
    """Radius of the initial SDF sphere, in units of half the canonical cube's side."""
    n_traverse: int = 4
    leg_angle_deg: float = 30.0
    # ---------------------------------------------------------------- loss weights
    w_body: float = 10.0
    w_scan: float = 1.0
    w_cycle: float = 0.1
    w_latent: float = 0.01
    w_edge: float = 0.1
    w_sparsity: float = 1e-3
    sparsity_power: float = 0.8
    w_surface: float = 1.0
    w_normal: float = 1.0
    w_eikonal: float = 0.1
    w_bbox: float = 10.0
    w_posemap: float = 1.0
    # ---------------------------------------------------------------- samples per frame and step
    scan_points: int = 5000
    body_points: int = 5000
    box_points: int = 2000
    edge_points: int = 5000
    boundary_points: int = 500
    sigma_body: float = 0.1
    sigma_surface: float = 0.01
    """Offsets of the near-surface Eikonal samples (metres)."""


# --------------------------------------------------------------------------------------------- networks
class SkinningMLP(nn.Module):
    """Skinning weights of points (plus an optional per-point code): ``depth`` LeakyReLU layers of
    ``width`` with the input concatenated again at the middle layer, a softmax over the J bones."""

    def __init__(self, num_joints: int, *, width: int, depth: int, code_dim: int = 0, centre: Tensor,
                 scale: float) -> None:
        super().__init__()
        d_in = 3 + int(code_dim)
        self.mid = max(1, int(depth) // 2)
        dims_in = [d_in] + [int(width)] * int(depth)
        dims_in[self.mid] = int(width) + d_in
        self.layers = nn.ModuleList(nn.Linear(a, int(width)) for a in dims_in[:-1])
        self.out = nn.Linear(int(width), int(num_joints))
        self.register_buffer("centre", centre.detach().reshape(3).float())
        self.scale = float(scale)

    def forward(self, x: Tensor, code: Tensor | None = None) -> Tensor:
        """(P, 3) points [and (P, C) codes] → (P, J) weights (non-negative, summing to one)."""
        h0 = (x - self.centre) * self.scale
        if code is not None:
            h0 = torch.cat([h0, code], -1)
        h = h0
        for k, lin in enumerate(self.layers):
            if k == self.mid:
                h = torch.cat([h, h0], -1)
            h = F.leaky_relu(lin(h), 0.1)
        return F.softmax(self.out(h), dim=-1)


def traverse_map(parents: np.ndarray, n_traverse: int) -> Tensor:
    """(J, J) row-normalised map of each joint to the joints within ``n_traverse`` edges of the
    kinematic tree (itself included): how SCANimate spreads a point's weights over nearby joints."""
    J = len(parents)
    adj = torch.eye(J)
    for j, p in enumerate(parents):
        if p >= 0:
            adj[j, p] = adj[p, j] = 1.0
    reach = torch.linalg.matrix_power(adj, int(n_traverse)) > 0
    m = reach.float()
    return m / m.sum(1, keepdim=True)


def pose_quaternions(pose: Tensor) -> Tensor:
    """(..., J, 3) axis-angle → (..., J − 1, 4) quaternions minus the identity, root excluded (zero at
    the rest pose)."""
    q = matrix_to_quaternion(axis_angle_to_matrix(pose[..., 1:, :].double()))
    return (q - q.new_tensor([1.0, 0.0, 0.0, 0.0])).float()


class LocalPoseSDF(nn.Module):
    """The canonical signed distance f(x_c, θ) (negative inside) with SCANimate's local pose feature.

    The feature of a point is ``(w_c(x) A)_j q_j`` for the non-root joints j: its forward weights
    spread by the learned joint map A (initialised to :func:`traverse_map`), times each joint's
    quaternion feature (:func:`pose_quaternions`), 4(J − 1) values.
    """

    def __init__(self, num_joints: int, parents: np.ndarray, s: ScanimateSettings, *, centre: Tensor,
                 side: float) -> None:
        super().__init__()
        J = int(num_joints)
        self.pose_dim = 4 * (J - 1)
        init = traverse_map(np.asarray(parents), s.n_traverse)
        self.register_buffer("map_init", init)
        self.joint_map = nn.Parameter(init.clone())
        self.register_buffer("centre", centre.detach().reshape(3).float())
        self.scale = 2.0 / float(side)
        d_in = 3 + self.pose_dim
        w, self.skip = int(s.sdf_width), int(s.sdf_skip)
        if w <= d_in:
            from fite.errors import ConfigError

            raise ConfigError(f"scanimate.sdf_width {w}: expected more than the SDF's input, 3 + 4(J - 1) = {d_in} "
                              f"values for this body's {J} joints")
        dims_in = [d_in] + [w] * int(s.sdf_depth)
        dims_out = [w] * int(s.sdf_depth) + [1]
        dims_out[self.skip - 1] = w - d_in
        layers = []
        for k, (a, b) in enumerate(zip(dims_in, dims_out, strict=True)):
            lin = nn.Linear(a, b)
            if k == len(dims_in) - 1:  # geometric init: f ≈ |x| − r (IGR)
                nn.init.normal_(lin.weight, mean=math.sqrt(math.pi) / math.sqrt(a), std=1e-4)
                nn.init.constant_(lin.bias, -float(s.init_radius))
            else:
                nn.init.normal_(lin.weight, 0.0, math.sqrt(2) / math.sqrt(b))
                nn.init.zeros_(lin.bias)
                if k == 0 or k == self.skip:  # the pose feature starts unused: the same sphere for every pose
                    with torch.no_grad():
                        lin.weight[:, -self.pose_dim:] = 0.0
            layers.append(weight_norm(lin))
        self.layers = nn.ModuleList(layers)
        self.act = nn.Softplus(beta=float(s.softplus_beta))

    def pose_feature(self, weights: Tensor, quats: Tensor) -> Tensor:
        """(P, J) forward weights and (P, J − 1, 4) or (J − 1, 4) joint quaternion features → (P, 4(J − 1))."""
        spread = (weights @ self.joint_map)[:, 1:]  # (P, J − 1)
        return (spread[:, :, None] * quats).flatten(1)

    def forward(self, x_c: Tensor, feature: Tensor) -> Tensor:
        """(P, 3) canonical points, (P, 4(J − 1)) pose features → (P,) signed distances (metres)."""
        x = (x_c - self.centre) * self.scale
        inp = torch.cat([x, feature], -1)
        h, last = inp, len(self.layers) - 1
        for k, lin in enumerate(self.layers):
            if k == self.skip:
                h = torch.cat([h, inp], -1) / math.sqrt(2)
            h = lin(h)
            if k < last:
                h = self.act(h)
        return h[:, 0] / self.scale

    def posemap_loss(self) -> Tensor:
        """Mean |A| outside the initial neighbourhood: keeps each point's pose feature local."""
        return (self.joint_map.abs() * (self.map_init == 0)).mean()


class ScanimateModel(nn.Module):
    """SCANimate's networks: ``inverse`` (posed point + frame code), ``forward_skin``, ``sdf`` and the
    per-frame latent codes ``codes``."""

    def __init__(self, body: SkinnedBody, s: ScanimateSettings, num_frames: int, *, centre: Tensor,
                 side: float) -> None:
        super().__init__()
        J = body.num_joints
        self.inverse = SkinningMLP(J, width=s.skin_width, depth=s.skin_depth, code_dim=s.latent_dim,
                                   centre=centre, scale=2.0 / side)
        self.forward_skin = SkinningMLP(J, width=s.skin_width, depth=s.skin_depth, centre=centre,
                                        scale=2.0 / side)
        self.sdf = LocalPoseSDF(J, np.asarray(body.parents), s, centre=centre, side=side)
        self.codes = nn.Embedding(max(1, int(num_frames)), int(s.latent_dim))
        nn.init.normal_(self.codes.weight, 0.0, 1e-2)

    def skinning_parameters(self) -> list[nn.Parameter]:
        return [*self.inverse.parameters(), *self.forward_skin.parameters(), *self.codes.parameters()]


# ----------------------------------------------------------------------------------------- geometry
def blend_transforms(weights: Tensor, B: Tensor) -> Tensor:
    """(P, J) weights, (J, 4, 4) transforms → (P, 4, 4) blended transforms Σ_j w_j B_j."""
    return torch.einsum("pj,jab->pab", weights, B.to(weights.dtype))


def canonicalise(weights: Tensor, B: Tensor, x_p: Tensor, n_p: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
    """Canonical points x_c = T⁻¹ x_p of posed points under their blended transforms, and canonical unit
    normals ∝ Tᵀ n_p (the inverse transpose of T⁻¹) when ``n_p`` is given."""
    T = blend_transforms(weights, B)
    R, t = T[:, :3, :3], T[:, :3, 3]
    x_c = torch.linalg.solve(R, (x_p - t)[:, :, None])[..., 0]
    n_c = None if n_p is None else F.normalize((R.transpose(1, 2) @ n_p[:, :, None])[..., 0], dim=-1)
    return x_c, n_c


def repose(weights: Tensor, B: Tensor, x_c: Tensor) -> Tensor:
    """Posed points Σ_j w_j B_j x_c of canonical points under (P, J) weights."""
    T = blend_transforms(weights, B)
    return (T[:, :3, :3] @ x_c[:, :, None])[..., 0] + T[:, :3, 3]


# ------------------------------------------------------------------------------------------- frames
@dataclass(frozen=True)
class ScanimateFrame:
    """One training scan prepared for SCANimate (no translation).

    Attributes:
        points, normals: (S, 3) float32 samples of the scan surface and their outward normals.
        prior: (S, J) float32 the body's weights at each sample's nearest posed body vertex.
        verts: (V, 3) float32 scan vertices; edges: (E, 2) int64 the scan's unique edges.
        body_posed: (Vb, 3) float32 the posed body's vertices.
        B: (J, 4, 4) float32 canonical→posed bone transforms; quats: (J − 1, 4) float32 pose feature.
        index: the frame's latent code; name: its file stem.
    """

    points: Tensor
    normals: Tensor
    prior: Tensor
    verts: Tensor
    edges: Tensor
    body_posed: Tensor
    B: Tensor
    quats: Tensor
    index: int
    name: str

    def to(self, device) -> ScanimateFrame:
        move = {k: getattr(self, k).to(device) for k in ("points", "normals", "prior", "verts", "edges",
                                                          "body_posed", "B", "quats")}
        return ScanimateFrame(**move, index=self.index, name=self.name)


def root_free(body: SkinnedBody, pose: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(``pose`` with the root's rotation removed, the root rotation R (3, 3), its pivot j₀ (3,)), float64:
    the body posed by ``pose`` is R (x − j₀) + j₀ of the body posed by the first (before translation)."""
    pose = torch.as_tensor(pose, dtype=torch.float64).reshape(body.num_joints, 3)
    local = pose.clone()
    local[0] = 0.0
    return local, axis_angle_to_matrix(pose[0]), body.joints[0].to(torch.float64)


def scanimate_frames(body: SkinnedBody, scans: list, canonical_pose: Tensor, *, samples: int = 50_000,
                     seed: int = 0, remove_root: bool = True) -> list[ScanimateFrame]:
    """Prepared frames from scan frames with closed meshes (``fite.data.ScanFrame``): ``samples`` area
    samples with normals per scan, their nearest posed body vertices' weights (KD-tree), the scan's edges,
    the posed body and the bone transforms relative to ``canonical_pose``. With ``remove_root`` (as
    SCANimate trains) each scan is first turned back by its root rotation (:func:`root_free`), so the
    skinning nets see every frame's body facing the same way and the pose keeps only its local part."""
    from fite.geometry.knn import nearest
    from fite.geometry.sampling import sample_surface
    from fite.template.correspondence import bone_transforms

    out, weights = [], body.weights.detach().float()
    for i, fr in enumerate(scans):
        pose = torch.as_tensor(fr.pose, dtype=torch.float64).reshape(body.num_joints, 3)
        v = np.asarray(fr.scan_v, dtype=np.float64) - np.asarray(fr.transl, dtype=np.float64)
        if remove_root:
            pose, R, j0 = root_free(body, pose)
            v = (v - j0.numpy()) @ R.numpy() + j0.numpy()  # Rᵀ (v − j₀) + j₀, row vectors
        f = np.asarray(fr.scan_f, dtype=np.int64)
        s = sample_surface(v, f, samples, rng=seed + i)
        posed = body.posed_vertices(pose).detach().double().numpy()
        _, idx = nearest(s.points, posed)
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        out.append(ScanimateFrame(
            torch.from_numpy(s.points).float(), torch.from_numpy(s.normals).float(), weights[torch.from_numpy(idx)],
            torch.from_numpy(v).float(), torch.from_numpy(np.unique(e, axis=0)), torch.from_numpy(posed).float(),
            bone_transforms(body, pose, canonical_pose).float(), pose_quaternions(pose), i, fr.name))
    return out


# ------------------------------------------------------------------------------------------- losses
def _pick(n: int, k: int, generator: torch.Generator, device) -> Tensor:
    return torch.randint(n, (k,), generator=generator).to(device)


def skinning_losses(model: ScanimateModel, fr: ScanimateFrame, rest_body: Tensor, body_weights: Tensor,
                    s: ScanimateSettings, generator: torch.Generator, *, cycle: bool) -> dict[str, Tensor]:
    """One frame's skinning-phase terms (unweighted): ``body_p``/``body_c`` and ``scan_p``/``scan_c`` (the
    inverse and the forward net against the body's weights), ``edge``, ``wedge``, ``sparsity``, ``latent``
    and, with ``cycle``, ``cycle``."""
    dev = fr.points.device
    code = model.codes(torch.tensor([fr.index], device=dev))[0]
    bi = _pick(len(rest_body), s.body_points, generator, dev)
    w_bp = model.inverse(fr.body_posed[bi], code.expand(len(bi), -1))
    w_bc = model.forward_skin(rest_body[bi])
    body_p = ((w_bp - body_weights[bi]) ** 2).sum(-1).mean()
    body_c = ((w_bc - body_weights[bi]) ** 2).sum(-1).mean()
    si = _pick(len(fr.points), s.scan_points, generator, dev)
    x_p, prior = fr.points[si], fr.prior[si]
    w_p = model.inverse(x_p, code.expand(len(si), -1))
    x_c, _ = canonicalise(w_p, fr.B, x_p)
    # before the cycle phase each net learns alone: the forward net's terms at the canonical points do
    # not move the inverse net that put them there (as SCANimate's first phase trains them)
    w_c = model.forward_skin(x_c if cycle else x_c.detach())
    scan_p = ((w_p - prior) ** 2).sum(-1).mean()
    scan_c = ((w_c - prior) ** 2).sum(-1).mean()
    ei = _pick(len(fr.edges), s.edge_points, generator, dev)
    ends = fr.verts[fr.edges[ei].reshape(-1)]  # (2E, 3): both ends of each edge, interleaved
    w_e = model.inverse(ends, code.expand(len(ends), -1))
    c_e, _ = canonicalise(w_e, fr.B, ends)
    posed_len = (ends[0::2] - ends[1::2]).norm(dim=-1)
    canon_len = (c_e[0::2] - c_e[1::2]).norm(dim=-1)
    # relative squared change of each edge, capped at 1: where the blended transform is near-singular
    # (weights mixing bones that point apart) a canonical edge can be metres long and its gradient
    # would swamp every other term
    rel = ((canon_len - posed_len) / posed_len.clamp_min(1e-6)) ** 2
    edge = rel.clamp(max=1.0).mean()
    wf = model.forward_skin(c_e if cycle else c_e.detach())
    wedge = ((w_e[0::2] - w_e[1::2]) ** 2).sum(-1).mean() + ((wf[0::2] - wf[1::2]) ** 2).sum(-1).mean()
    sparsity = (w_p + 1e-8).pow(s.sparsity_power).sum(-1).mean()
    out = {"body_p": body_p, "body_c": body_c, "scan_p": scan_p, "scan_c": scan_c, "edge": edge, "wedge": wedge, "sparsity": sparsity,
           "latent": (code ** 2).sum()}
    if cycle:
        out["cycle"] = (w_c - w_p).abs().sum(-1).mean()
    return out


def _sdf_and_gradient(model: ScanimateModel, x: Tensor, quats: Tensor) -> tuple[Tensor, Tensor]:
    """f and ∇_x f at (P, 3) canonical points (the gradient through the pose feature's weights too)."""
    x = x.detach().requires_grad_(True)
    feat = model.sdf.pose_feature(model.forward_skin(x), quats)
    f = model.sdf(x, feat)
    (g,) = torch.autograd.grad(f.sum(), x, create_graph=True)
    return f, g


def sdf_losses(model: ScanimateModel, fr: ScanimateFrame, rest_body: Tensor, lower: Tensor, side: float,
               s: ScanimateSettings, generator: torch.Generator) -> dict[str, Tensor]:
    """One frame's SDF-phase terms (unweighted): ``surface``, ``normal``, ``eikonal``, ``bbox``; the
    scan is canonicalised by the (frozen) inverse skinning."""
    dev = fr.points.device
    si = _pick(len(fr.points), s.scan_points, generator, dev)
    with torch.no_grad():
        code = model.codes(torch.tensor([fr.index], device=dev))[0]
        w_p = model.inverse(fr.points[si], code.expand(len(si), -1))
        x_c, n_c = canonicalise(w_p, fr.B, fr.points[si], fr.normals[si])
    f_s, g_s = _sdf_and_gradient(model, x_c, fr.quats)
    surface = f_s.abs().mean()
    normal = (g_s - n_c).norm(dim=-1).mean()
    near = x_c + s.sigma_surface * torch.randn(x_c.shape, generator=generator).to(dev)
    bi = _pick(len(rest_body), s.body_points, generator, dev)
    around = rest_body[bi] + s.sigma_body * torch.randn((len(bi), 3), generator=generator).to(dev)
    box = lower + side * torch.rand((s.box_points, 3), generator=generator).to(dev)
    _, g_e = _sdf_and_gradient(model, torch.cat([near, around, box]), fr.quats)
    eikonal = ((g_e.norm(dim=-1) - 1.0) ** 2).mean()
    face = torch.rand((s.boundary_points, 3), generator=generator)
    axis = torch.randint(3, (s.boundary_points,), generator=generator)
    face[torch.arange(s.boundary_points), axis] = torch.randint(2, (s.boundary_points,), generator=generator).float()
    bpts = lower + side * face.to(dev)
    with torch.no_grad():
        bw = model.forward_skin(bpts)
    f_b = model.sdf(bpts, model.sdf.pose_feature(bw, fr.quats))
    return {"surface": surface, "normal": normal, "eikonal": eikonal, "bbox": F.relu(-f_b).mean()}


# ------------------------------------------------------------------------------------------ training
PHASES = ("skinning", "cycle", "sdf")
SCHEDULES = ("published", "constant")


def _decays(epoch: int, epochs: int, *, quarter: float = 1.0) -> float:
    """SCANimate's step decay of one phase at ``epoch`` of ``epochs``: ×0.1 from epoch ⌊N/2⌋ and again
    from 3⌊N/4⌋ (one decay where the two coincide), and ``quarter`` from ⌊N/4⌋."""
    tenths = sum(1 for b in {epochs // 2, 3 * (epochs // 4)} if b <= epoch)
    return (quarter if epochs // 4 <= epoch else 1.0) * 0.1 ** tenths


def schedule_factors(phase: str, epoch: int, phase_epochs: tuple[int, int, int], schedule: str) -> tuple[float, float]:
    """(learning-rate factor, cycle-weight factor) at ``epoch`` of ``phase``.

    ``published``: SCANimate's training script. The skinning phase decays ×0.1 at its half and three
    quarters; the cycle phase continues the skinning optimiser at that lowered rate, decays it the same
    way and raises the cycle weight ×10 at each of those epochs; the SDF phase (its own optimiser) halves
    at a quarter and decays ×0.1 at the half and three quarters. ``constant``: one rate and cycle weight.
    """
    if schedule == "constant":
        return 1.0, 1.0
    n_skin, n_cycle, n_sdf = phase_epochs
    if phase == "skinning":
        return _decays(epoch, n_skin), 1.0
    if phase == "cycle":
        ramp = _decays(epoch, n_cycle)
        start = _decays(n_skin - 1, n_skin) if n_skin > 0 else 1.0
        return start * ramp, 1.0 / ramp
    return _decays(epoch, n_sdf, quarter=0.5), 1.0


@dataclass
class ScanimateTraining:
    """SCANimate's training state and one step of it: the skinning phase (``skin_steps``), the skinning
    phase with cycle consistency (``cycle_steps``), then the SDF phase (``sdf_steps``) with the skinning
    frozen. Two Adams (skinning, SDF), their rates and the cycle weight set every step by ``schedule``
    (epochs of ``steps_per_epoch`` steps); a checkpoint of :meth:`state` restored by :meth:`load` continues
    exactly (fixed threads)."""

    model: ScanimateModel
    skin_optimiser: torch.optim.Optimizer
    sdf_optimiser: torch.optim.Optimizer
    frames: list[ScanimateFrame]
    settings: ScanimateSettings
    canonical_pose: Tensor
    rest_body: Tensor
    body_weights: Tensor
    lower: Tensor
    side: float
    phase_steps: tuple[int, int, int]
    batch_size: int
    grad_clip: float
    seed: int
    generator: torch.Generator
    step: int = 0
    lr: float = 4e-3
    steps_per_epoch: int = 1
    schedule: str = "published"
    """``published`` or ``constant`` (:func:`schedule_factors`)."""

    @classmethod
    def start(cls, body: SkinnedBody, frames: list[ScanimateFrame], s: ScanimateSettings, *, centre: Tensor,
              side: float, phase_steps: tuple[int, int, int], batch_size: int, lr: float, grad_clip: float,
              generator: torch.Generator, num_codes: int | None = None, steps_per_epoch: int = 1,
              schedule: str = "published", device: torch.device | str = "cpu") -> ScanimateTraining:
        """Fresh networks for ``frames`` on ``device`` (initialised on the CPU from ``generator``)."""
        dev = torch.device(device)
        cp = body.canonical_pose(s.leg_angle_deg).to(torch.float64)
        seed = int(torch.randint(2**31 - 1, (1,), generator=generator))
        torch.manual_seed(seed)
        model = ScanimateModel(body, s, num_codes if num_codes is not None else len(frames),
                               centre=centre.float(), side=side).to(dev)
        lower = (centre.float() - side / 2).to(dev)
        return cls(model, torch.optim.Adam(model.skinning_parameters(), lr=lr),
                   torch.optim.Adam(model.sdf.parameters(), lr=lr), [f.to(dev) for f in frames], s, cp,
                   body.posed_vertices(cp).detach().float().to(dev), body.weights.detach().float().to(dev),
                   lower, float(side), tuple(int(n) for n in phase_steps), int(batch_size), float(grad_clip), seed,
                   torch.Generator().manual_seed(seed + 1), lr=float(lr), steps_per_epoch=max(1, int(steps_per_epoch)),
                   schedule=schedule)

    @property
    def total_steps(self) -> int:
        return sum(self.phase_steps)

    @property
    def phase(self) -> str:
        """The phase the next step belongs to."""
        a, b, _ = self.phase_steps
        return PHASES[0] if self.step < a else PHASES[1] if self.step < a + b else PHASES[2]

    def factors(self) -> tuple[float, float]:
        """(learning-rate factor, cycle-weight factor) of the next step (:func:`schedule_factors`)."""
        a, b, _ = self.phase_steps
        start = {"skinning": 0, "cycle": a, "sdf": a + b}[self.phase]
        epochs = tuple(n // self.steps_per_epoch for n in self.phase_steps)
        return schedule_factors(self.phase, (self.step - start) // self.steps_per_epoch, epochs, self.schedule)

    def _items(self) -> list[int]:
        from fite.template.train import frame_order

        return frame_order(len(self.frames), self.batch_size, self.step, self.seed)

    def step_once(self) -> dict:
        """One optimiser step of the current phase; returns its loss parts (``loss``, ``phase`` and each term)."""
        s, phase = self.settings, self.phase
        for p in self.model.skinning_parameters():  # frozen in the SDF phase: no gradients computed for them
            p.requires_grad_(phase != "sdf")
        sums: dict[str, Tensor] = {}
        items = self._items()
        for k in items:
            fr = self.frames[k]
            if phase == "sdf":
                terms = sdf_losses(self.model, fr, self.rest_body, self.lower, self.side, s, self.generator)
            else:
                terms = skinning_losses(self.model, fr, self.rest_body, self.body_weights, s, self.generator,
                                        cycle=phase == "cycle")
            for name, v in terms.items():
                sums[name] = sums.get(name, 0.0) + v / len(items)
        lr_factor, cycle_factor = self.factors()
        if phase == "sdf":
            sums["posemap"] = self.model.sdf.posemap_loss()
            lam = {"surface": s.w_surface, "normal": s.w_normal, "eikonal": s.w_eikonal, "bbox": s.w_bbox,
                   "posemap": s.w_posemap}
            opt, params = self.sdf_optimiser, list(self.model.sdf.parameters())
        else:
            lam = {"body_p": s.w_body, "body_c": s.w_body, "scan_p": s.w_scan, "scan_c": s.w_scan,
                   "edge": s.w_edge, "wedge": s.w_edge, "sparsity": s.w_sparsity, "latent": s.w_latent,
                   "cycle": s.w_cycle * cycle_factor}
            opt, params = self.skin_optimiser, self.model.skinning_parameters()
        for group in opt.param_groups:
            group["lr"] = self.lr * lr_factor
        loss = sum(lam[k] * v for k, v in sums.items())
        opt.zero_grad(set_to_none=True)
        self.model.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, self.grad_clip)
        opt.step()
        self.step += 1
        return {"loss": float(loss.detach()), "phase": phase, "lr": self.lr * lr_factor,
                **{k: float(v.detach()) for k, v in sums.items()}}

    def state(self) -> dict:
        return {"model": self.model.state_dict(), "skin_optimiser": self.skin_optimiser.state_dict(),
                "sdf_optimiser": self.sdf_optimiser.state_dict(), "generator": self.generator.get_state(),
                "seed": self.seed, "step": self.step}

    def load(self, blob: dict) -> None:
        self.model.load_state_dict(blob["model"])
        self.skin_optimiser.load_state_dict(blob["skin_optimiser"])
        self.sdf_optimiser.load_state_dict(blob["sdf_optimiser"])
        self.generator.set_state(blob["generator"])
        self.seed, self.step = int(blob["seed"]), int(blob["step"])


# -------------------------------------------------------------------------------------------- output
def canonical_sdf(model: ScanimateModel, quats: Tensor, points: np.ndarray, *, chunk: int = 65_536) -> np.ndarray:
    """Signed distances at (N, 3) canonical points for one pose's (J − 1, 4) feature, without gradients."""
    dev = model.sdf.centre.device
    out = []
    with torch.no_grad():
        for a in range(0, len(points), chunk):
            x = torch.from_numpy(np.ascontiguousarray(points[a:a + chunk], dtype=np.float32)).to(dev)
            out.append(model.sdf(x, model.sdf.pose_feature(model.forward_skin(x), quats.to(dev))).cpu().numpy())
    return np.concatenate(out)


def posed_surface(model: ScanimateModel, B: Tensor, quats: Tensor, lower: np.ndarray, side: float, *,
                  resolution: int, coarse_resolution: int):
    """The posed surface of one pose: marching cubes of the canonical SDF at that pose's feature over the
    canonical cube (every piece marching cubes finds), vertices moved by the forward skinning. Returns (canonical ExtractedMesh, (V, 3) posed
    vertices, no translation)."""
    from fite.template import extract as ex

    mesh = ex.extract_levelset(lambda p: -canonical_sdf(model, quats, p), lower, side,
                               resolution=resolution, coarse_resolution=coarse_resolution, keep="all")
    dev = model.sdf.centre.device
    with torch.no_grad():
        x = torch.from_numpy(np.ascontiguousarray(mesh.v, dtype=np.float32)).to(dev)
        posed = repose(model.forward_skin(x), B.to(dev), x).cpu().numpy()
    return mesh, posed


def cycle_errors(model: ScanimateModel, fr: ScanimateFrame, *, points: int = 20_000) -> dict[str, float]:
    """Cycle consistency on a frame's posed scan points: x_p → inverse skinning → x_c → forward skinning →
    x̂_p. Returns the point error |x̂_p − x_p| (mean, p95, metres) and the weights' L1 |w_c − w_p| (mean)."""
    dev = fr.points.device
    with torch.no_grad():
        x_p = fr.points[:points]
        code = model.codes(torch.tensor([fr.index], device=dev))[0]
        w_p = model.inverse(x_p, code.expand(len(x_p), -1))
        x_c, _ = canonicalise(w_p, fr.B, x_p)
        w_c = model.forward_skin(x_c)
        d = (repose(w_c, fr.B, x_c) - x_p).norm(dim=-1).cpu().numpy()
        l1 = (w_c - w_p).abs().sum(-1).mean()
    return {"point_mean_m": float(d.mean()), "point_p95_m": float(np.percentile(d, 95)),
            "weights_l1": float(l1)}
