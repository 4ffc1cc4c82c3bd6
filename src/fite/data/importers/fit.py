"""Fit SMPL-family shape and poses to posed model vertices of the same topology (ReSynth's body_verts).

The target is the posed minimal body in world space; the model is LBS of the shaped template
(``v_template + shapedirs @ betas``, joints ``J_regressor @ v_shaped``) with fite's kinematics, so
the fitted pose drives a fite body exactly as it drives this model. Pose blend shapes are not
modelled (fite's SkinnedBody is pure LBS): with a real SMPL-X target they are part of the residual.

Two stages, both L-BFGS on the mean squared vertex distance, float64:
1. shape: betas (shared) + pose + transl of up to ``shape_frames`` evenly spread frames;
2. pose: betas fixed, pose + transl of every frame, in batches of ``batch_size`` frames.
Each frame starts from a rigid (Kabsch) alignment of the shaped template, which sets the root
rotation and translation.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from fite.body import SmplModel, axis_angle_to_matrix, forward_kinematics, matrix_to_axis_angle
from fite.errors import ConfigError, DataError

log = logging.getLogger(__name__)

BODY_JOINTS = 22  # SMPL-family joints up to the wrists: pelvis .. right_wrist
CONVERGED_REL = 1e-9  # a Levenberg-Marquardt step that lowers the squared error less than this stops
EXACT_RMS = 1e-6  # metres: a frame fitted to this rms is exact (float32 targets reach ~1e-8)
STUCK_DAMPING = 1e6  # damping this high means no step helps any more: the fit is at its floor


@dataclass(frozen=True)
class FitSettings:
    """Settings of :func:`fit_poses`.

    Attributes:
        joints: "all" fits every joint (SMPL-X: jaw, eyes and fingers too); "body" fits the first 22
            (pelvis to wrists) and keeps the others at zero.
        num_betas: shape coefficients fitted (SMPL-X: the first of its shape dims).
        fit_vertices: vertices the fit uses (each bone's most-weighted ones, then evenly spread
            ones); the error is reported on all of them.
        shape_frames: frames used in the shape stage.
        batch_size: frames per batch in the pose stage.
        iterations: most Levenberg-Marquardt steps per batch (and per shape round).
    """

    joints: str = "all"
    num_betas: int = 10
    fit_vertices: int = 3000
    shape_frames: int = 16
    batch_size: int = 16
    iterations: int = 50


DEFAULT_FIT = FitSettings()


@dataclass(frozen=True)
class PoseFit:
    """Fitted parameters.

    Attributes:
        betas: (S,) float64 shape coefficients shared by all frames.
        pose: (B, J, 3) float64 axis-angle poses (root first; fixed joints are zero).
        transl: (B, 3) float64 translations (world = LBS + transl, root rotated about the pelvis).
        rms_mm: (B,) float64 root-mean-square vertex distance of each frame after the fit, mm.
    """

    betas: np.ndarray
    pose: np.ndarray
    transl: np.ndarray
    rms_mm: np.ndarray


class _Lbs:
    """LBS of the model's shaped template, batched over frames."""

    def __init__(self, model: SmplModel, num_betas: int, idx: np.ndarray | None = None) -> None:
        f64 = torch.float64
        self.idx = None if idx is None else torch.from_numpy(idx)
        self.v_template = torch.tensor(model.v_template, dtype=f64)
        self.shapedirs = torch.tensor(model.shapedirs[:, :, :num_betas], dtype=f64)  # (V, 3, S)
        self.J_regressor = torch.tensor(model.J_regressor, dtype=f64)
        w = model.weights if idx is None else model.weights[idx]
        self.W = torch.tensor(w, dtype=f64)  # (V', J): the vertices this LBS returns
        self.parents = torch.tensor(model.parents, dtype=torch.long)

    def shaped(self, betas: Tensor) -> tuple[Tensor, Tensor]:
        v = self.v_template + self.shapedirs @ betas  # (V, 3)
        joints = self.J_regressor @ v  # (J, 3)
        return (v if self.idx is None else v[self.idx]), joints

    def __call__(self, betas: Tensor, pose: Tensor, transl: Tensor) -> Tensor:
        """(S,), (B, J, 3), (B, 3) -> (B, V, 3) posed vertices in world space."""
        v, joints = self.shaped(betas)
        A = forward_kinematics(pose, joints, self.parents, transl).A  # (B, J, 4, 4)
        B, J = A.shape[:2]
        T = (self.W @ A[:, :, :3].reshape(B, J, 12)).reshape(B, -1, 3, 4)  # (B, V, 3, 4)
        v_h = torch.cat([v, torch.ones_like(v[:, :1])], 1)  # (V, 4)
        return (T * v_h[None, :, None, :]).sum(-1)


def _kabsch(x: np.ndarray, y: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted rigid fit y ≈ R (x − cx) + cy per frame: x (V, 3), y (B, V, 3), c (V,) weights."""
    c = c / c.sum()
    cx = c @ x  # (3,)
    cy = np.einsum("v,bvi->bi", c, y)  # (B, 3)
    H = np.einsum("v,vi,bvj->bij", c, x - cx, y - cy[:, None])  # (B, 3, 3)
    U, _, Vt = np.linalg.svd(H)
    D = np.tile(np.eye(3), (len(y), 1, 1))
    D[:, 2, 2] = np.sign(np.linalg.det(Vt.transpose(0, 2, 1) @ U.transpose(0, 2, 1)))
    return Vt.transpose(0, 2, 1) @ D @ U.transpose(0, 2, 1), cx, cy


def bone_init(
    v: np.ndarray, joints: np.ndarray, weights: np.ndarray, parents: np.ndarray, target: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Initial (B, J, 3) pose and (B, 3) transl from a rigid fit of each bone's vertices.

    Bone j's world rotation is a Kabsch fit of the rest vertices to the targets, weighted by
    ``w_vj ** 4`` (vertices that follow bone j alone count most); the local rotation is
    R_parent^T R_j. A bone with less than one vertex's worth of weight keeps its parent's rotation.
    The root's fit, written as R (v − j0) + j0 + t, gives transl.
    """
    B, J = len(target), len(joints)
    R = np.tile(np.eye(3), (B, J, 1, 1))
    pose = np.zeros((B, J, 3))
    transl = np.zeros((B, 3))
    for j in range(J):
        c = weights[:, j] ** 4
        p = int(parents[j])
        if c.sum() < 1.0 and j > 0:
            R[:, j] = R[:, p]
            continue
        R[:, j], cx, cy = _kabsch(v, target, c if c.sum() >= 1.0 else np.ones(len(v)))
        if j == 0:
            transl = cy - R[:, 0] @ cx + R[:, 0] @ joints[0] - joints[0]
    local = R.copy()
    local[:, 1:] = np.swapaxes(R[:, parents[1:]], -1, -2) @ R[:, 1:]
    pose = matrix_to_axis_angle(torch.from_numpy(local)).numpy()
    return pose, transl


def fit_vertex_subset(weights: np.ndarray, n: int) -> np.ndarray:
    """Sorted indices of at most ``n`` vertices: each joint's most-weighted ones, then an even spread."""
    V, J = weights.shape
    if V <= n:
        return np.arange(V)
    per_joint = max(1, n // (2 * J))
    top = np.argsort(-weights, axis=0)[:per_joint].reshape(-1)
    rest = np.setdiff1d(np.arange(V), top)
    fill = rest[np.linspace(0, len(rest) - 1, max(0, n - len(np.unique(top)))).astype(int)]
    return np.unique(np.concatenate([top, fill]))


def _subtree_matrix(parents: np.ndarray) -> np.ndarray:
    """(J, J) M with M[a, k] = 1 when joint k is a or a descendant of a."""
    J = len(parents)
    M = np.eye(J)
    for k in range(1, J):  # parents precede children
        M[:, k] = np.maximum(M[:, k], M[:, parents[k]])
    return M


def _jacobian(lbs: _Lbs, betas: Tensor, pose: Tensor, transl: Tensor, target: Tensor, M: Tensor,
              free: int, with_betas: bool):
    """Residuals (B, 3V), pose+transl Jacobian (B, 3V, P), betas Jacobian (B, 3V, S) or None, FK.

    The pose Jacobian is analytic: a world-frame rotation δ_a about the posed joint p_a moves
    vertex v by δ_a × (Σ_{k in subtree(a)} w_vk A_k v − s_va p_a), s_va = Σ_{k in subtree(a)} w_vk;
    transl moves it by the identity. The betas Jacobian is a forward difference.
    """
    v, joints = lbs.shaped(betas)
    kin = forward_kinematics(pose, joints, lbs.parents, transl)
    A, B, W = kin.A, pose.shape[0], lbs.W
    z = torch.einsum("bjik,vk->bvji", A[:, :, :3, :3], v) + A[:, None, :, :3, 3]  # (B, V, J, 3)
    Wz = W[None, :, :, None] * z
    r = (Wz.sum(2) - target).reshape(B, -1)  # (B, 3V)
    Y = (M[:free] @ Wz.reshape(-1, W.shape[1], 3)).reshape(B, v.shape[0], free, 3)
    u = Y - (W @ M[:free].T)[None, :, :, None] * kin.joints[:, None, :free]  # (B, V, free, 3)
    ux, uy, uz = u.unbind(-1)
    o = torch.zeros_like(ux)
    Jr = -torch.stack([o, -uz, uy, uz, o, -ux, -uy, ux, o], -1).reshape(B, -1, free, 3, 3)
    Jr = Jr.permute(0, 1, 3, 2, 4).reshape(B, r.shape[1], free * 3)  # d x / d δ = −[u]×
    eye = torch.eye(3, dtype=r.dtype).expand(B, v.shape[0], 3, 3).reshape(B, r.shape[1], 3)
    Jb = None
    if with_betas:
        eps = 1e-6
        cols = []
        for k in range(len(betas)):
            b = betas.clone()
            b[k] += eps
            cols.append(((lbs(b, pose, transl) - target).reshape(B, -1) - r) / eps)
        Jb = torch.stack(cols, -1)  # (B, 3V, S)
    return r, torch.cat([Jr, eye], -1), Jb, kin


def _apply(lbs: _Lbs, kin, transl: Tensor, step: Tensor, M: Tensor, free: int) -> tuple[Tensor, Tensor]:
    """R_j ← exp(Σ_{a on the path to j} δ_a) R_j on world rotations, back to local axis-angle."""
    B = step.shape[0]
    delta = step[:, : free * 3].reshape(B, free, 3)
    cum = torch.einsum("aj,bai->bji", M[:free], delta)  # (B, J, 3)
    Rg = axis_angle_to_matrix(cum) @ kin.G[..., :3, :3]  # (B, J, 3, 3)
    local = Rg.clone()
    local[:, 1:] = Rg[:, lbs.parents[1:]].transpose(-1, -2) @ Rg[:, 1:]
    pose = matrix_to_axis_angle(local)
    pose[:, free:] = 0
    return pose, transl + step[:, free * 3:]


def _damp(H: Tensor, lam) -> Tensor:
    d = torch.diagonal(H, dim1=-2, dim2=-1)
    return H + torch.diag_embed(lam * d + 1e-12)


def _levenberg_marquardt(lbs: _Lbs, betas: Tensor, pose: Tensor, transl: Tensor, target: Tensor,
                         M: Tensor, free: int, iterations: int, fit_betas: bool):
    """Levenberg-Marquardt over pose + transl (+ shared betas, by a Schur complement).

    Without betas the frames are independent and each has its own damping; with betas one damping
    serves the whole batch. Returns betas, pose, transl.
    """
    B = pose.shape[0]
    lam = torch.full((B,) if not fit_betas else (1,), 1e-3, dtype=pose.dtype)
    err = _frame_sq_err(lbs, betas, pose, transl, target)
    done = torch.zeros(lam.shape, dtype=torch.bool)
    n_vert = target.shape[1]
    for _ in range(iterations):
        r, Jc, Jb, kin = _jacobian(lbs, betas, pose, transl, target, M, free, fit_betas)
        H = Jc.transpose(1, 2) @ Jc  # (B, P, P)
        g = (Jc.transpose(1, 2) @ r[..., None])[..., 0]  # (B, P)
        Hf = _damp(H, lam[:, None] if not fit_betas else lam)
        if fit_betas:
            C = Jc.transpose(1, 2) @ Jb  # (B, P, S)
            Hbb = _damp((Jb.transpose(1, 2) @ Jb).sum(0), lam)
            gb = (Jb.transpose(1, 2) @ r[..., None])[..., 0].sum(0)
            HinvC = torch.linalg.solve(Hf, C)  # (B, P, S)
            Hinvg = torch.linalg.solve(Hf, g)  # (B, P)
            S_ = Hbb - (C.transpose(1, 2) @ HinvC).sum(0)
            db = -torch.linalg.solve(S_, gb - (C.transpose(1, 2) @ Hinvg[..., None])[..., 0].sum(0))
            step = -Hinvg - (HinvC @ db)
            new_betas = betas + db
        else:
            step = -torch.linalg.solve(Hf, g)
            new_betas = betas
        new_pose, new_transl = _apply(lbs, kin, transl, step, M, free)
        new_err = _frame_sq_err(lbs, new_betas, new_pose, new_transl, target)
        if fit_betas:
            better = (new_err.sum() < err.sum()).expand(B)
            if bool(better[0]):
                betas = new_betas
        else:
            better = new_err < err
        pose = torch.where(better[:, None, None], new_pose, pose)
        transl = torch.where(better[:, None], new_transl, transl)
        rel = (err - new_err).clamp(min=0) / err.clamp(min=1e-30)
        err = torch.where(better, new_err, err)
        acc = better if not fit_betas else better[:1]
        lam = torch.where(acc, lam / 3, lam * 10).clamp(1e-7, 1e9)
        # A frame is done once an accepted step gains little, or steps keep failing (noise floor).
        done = done | (better & (rel < CONVERGED_REL)) | (lam >= STUCK_DAMPING)
        done = done | (err < EXACT_RMS**2 * n_vert if not fit_betas else err.sum() < EXACT_RMS**2 * n_vert * B)
        if bool(done.all()):
            break
    return betas, pose, transl


def _frame_sq_err(lbs: _Lbs, betas, pose, transl, target) -> Tensor:
    return (lbs(betas, pose, transl) - target).square().sum((-1, -2))  # (B,)


def fit_poses(
    model: SmplModel, target: np.ndarray, settings: FitSettings | None = None, *,
    progress: bool = False,
) -> PoseFit:
    """Fit shared betas and per-frame poses + translations to posed model vertices.

    Args:
        model: the SMPL-family model whose topology the targets have.
        target: (B, V, 3) float posed vertices in world space, metres.
        settings: joints fitted, betas, iterations, batching.
        progress: show a tqdm bar over the pose-stage batches.

    Returns:
        The fit; ``rms_mm`` from the fitted model itself (the caller measures the fite body too).

    Raises:
        DataError: the targets do not have the model's vertex count, or hold NaN/Inf.
        ConfigError: bad settings.
    """
    settings = DEFAULT_FIT if settings is None else settings
    target = np.asarray(target, dtype=np.float64)
    V, J = model.weights.shape
    if target.ndim != 3 or target.shape[1:] != (V, 3):
        raise DataError(f"body_verts have shape {target.shape}; expected (B, {V}, 3) for the "
                        f"{model.kind} model {model.path}")
    if not np.isfinite(target).all():
        raise DataError("body_verts contain NaN or Inf")
    if settings.joints not in ("all", "body"):
        raise ConfigError(f"--fit-joints {settings.joints!r}: expected all or body")
    if not 0 < settings.num_betas <= model.num_betas:
        raise ConfigError(f"--num-betas {settings.num_betas}: expected 1..{model.num_betas}")
    free = J if settings.joints == "all" else min(BODY_JOINTS, J)
    idx_v = fit_vertex_subset(model.weights, settings.fit_vertices)
    lbs = _Lbs(model, settings.num_betas, idx_v)
    full = _Lbs(model, settings.num_betas)
    target_all = target
    target = target[:, idx_v]
    M = torch.from_numpy(_subtree_matrix(model.parents))
    B = len(target)
    betas = torch.zeros(settings.num_betas, dtype=torch.float64)
    # Stage 1: shape from a few frames spread over the sequence, alternating poses and betas.
    idx = np.unique(np.linspace(0, B - 1, min(B, settings.shape_frames)).round().astype(int))
    tgt = torch.from_numpy(target[idx])
    p, t = _init(lbs, betas, model, target[idx], free)
    with torch.no_grad():
        betas, _, _ = _levenberg_marquardt(lbs, betas, p, t, tgt, M, free, settings.iterations,
                                           fit_betas=True)
    # Stage 2: every frame with the shape fixed.
    out_pose, out_transl, rms = np.zeros((B, J, 3)), np.zeros((B, 3)), np.zeros(B)
    starts = range(0, B, settings.batch_size)
    with torch.no_grad():
        for s in tqdm(starts, desc="fit poses", unit="batch", file=sys.stderr, disable=not progress):
            sl = slice(s, s + settings.batch_size)
            tgt = torch.from_numpy(target[sl])
            p, t = _init(lbs, betas, model, target[sl], free)
            _, p, t = _levenberg_marquardt(lbs, betas, p, t, tgt, M, free, settings.iterations,
                                           fit_betas=False)
            err = (full(betas, p, t) - torch.from_numpy(target_all[sl])).norm(dim=-1)  # (b, V)
            out_pose[sl], out_transl[sl] = p.numpy(), t.numpy()
            rms[sl] = err.square().mean(-1).sqrt().numpy() * 1000.0
    log.info("fit: shape from %d frames, %d betas; rms %.3f mm (worst %.3f)", len(idx),
             settings.num_betas, rms.mean(), rms.max())
    return PoseFit(betas.numpy(), out_pose, out_transl, rms)


def _init(lbs: _Lbs, betas: Tensor, model: SmplModel, target: np.ndarray, free: int):
    v, joints = lbs.shaped(betas)
    w = model.weights if lbs.idx is None else model.weights[lbs.idx.numpy()]
    pose, transl = bone_init(v.numpy(), joints.numpy(), w, model.parents, target)
    pose[:, free:] = 0
    return torch.from_numpy(pose), torch.from_numpy(transl)
