"""Losses of the point avatar and their schedules (method §4.6).

Nearest neighbours are found without gradients (KD-tree on a CPU, chunked ``torch.cdist`` on a GPU;
never an N×M matrix), then the distances are recomputed in torch from those indices, so gradients
flow through the distances as with the published Chamfer kernel.

Terms, per batch: s2m = mean over GT points of |gt − x_nn|²; m2s = mean over predicted points of
((q − x)·n_q)² with q the GT point nearest x (point-to-plane); normal = mean |n̂ − n_q| (L1 over
points × 3); rgl = mean (s·R r)²; latent = mean g²; predef = mean δ². Total:
``w_s2m·s2m + w_m2s·m2s + w_n(e)·normal + w_r(e)·rgl + w_latent·latent + w_r(e)/5·predef``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from fite._util.checks import check_shape
from fite.avatar.config import AvatarConfig
from fite.avatar.model import AvatarOutput
from fite.geometry.knn import KDTree

__all__ = ["nearest_indices", "nearest_indices_cdist", "PointLosses", "point_losses", "LossTerms",
           "loss_weights", "avatar_losses"]


def nearest_indices_cdist(query: Tensor, ref: Tensor, *, chunk_size: int = 4096) -> Tensor:
    """(N,) int64 index of each query's nearest ref point, by chunked ``torch.cdist`` (GPU path)."""
    out = []
    for i in range(0, len(query), chunk_size):
        out.append(torch.cdist(query[i:i + chunk_size], ref).argmin(dim=1))
    return torch.cat(out) if out else query.new_zeros(0, dtype=torch.int64)


def nearest_indices(query: Tensor, ref: Tensor, *, tree: KDTree | None = None) -> Tensor:
    """Index of each query point's nearest reference point, without gradients.

    Args:
        query: (N, 3) float points.
        ref: (M, 3) float points.
        tree: a prebuilt KD-tree over ``ref`` (CPU path), else one is built.

    Returns:
        (N,) int64 on query's device.
    """
    with torch.no_grad():
        if query.is_cuda:
            return nearest_indices_cdist(query.detach(), ref.detach())
        tree = KDTree(ref.detach().cpu().numpy()) if tree is None else tree
        _, idx = tree.query(query.detach().cpu().numpy())
    return torch.from_numpy(idx).to(query.device)


@dataclass(frozen=True)
class PointLosses:
    """Sums (not means) of one item's point terms and their counts.

    Attributes:
        s2m: sum over GT points of squared distance to the nearest prediction, m².
        m2s: sum over predictions of squared point-to-plane distance to the nearest GT point, m².
        normal: sum over predictions × 3 of |n̂ − n_gt|.
        num_gt, num_pred: counts.
    """

    s2m: Tensor
    m2s: Tensor
    normal: Tensor
    num_gt: int
    num_pred: int


def point_losses(x: Tensor, n: Tensor, gt: Tensor, gt_n: Tensor) -> PointLosses:
    """s2m, point-to-plane m2s and normal L1 sums of one predicted and one GT oriented cloud.

    Args:
        x: (P, 3) predicted points. n: (P, 3) predicted unit normals.
        gt: (M, 3) GT points. gt_n: (M, 3) GT unit normals.
    """
    dims = check_shape("x", x, "P 3", where="point_losses", kind="float")
    check_shape("n", n, "P 3", dims=dims, where="point_losses", kind="float")
    dg = check_shape("gt", gt, "M 3", where="point_losses", kind="float")
    check_shape("gt_n", gt_n, "M 3", dims=dg, where="point_losses", kind="float")
    idx_gt = nearest_indices(gt, x)  # (M,) nearest prediction of each GT point
    idx_x = nearest_indices(x, gt)  # (P,) nearest GT point of each prediction
    s2m = ((gt - x[idx_gt]) ** 2).sum()
    q, nq = gt[idx_x], gt_n[idx_x]
    m2s = (((q - x) * nq).sum(-1) ** 2).sum()
    normal = (n - nq).abs().sum()
    return PointLosses(s2m, m2s, normal, len(gt), len(x))


@dataclass(frozen=True)
class LossTerms:
    """Total loss and its unweighted terms (tensors, scalar)."""

    total: Tensor
    s2m: Tensor
    m2s: Tensor
    normal: Tensor
    rgl: Tensor
    latent: Tensor
    predef: Tensor

    def as_floats(self) -> dict[str, float]:
        return {k: float(getattr(self, k).detach()) for k in
                ("total", "s2m", "m2s", "normal", "rgl", "latent", "predef")}


def loss_weights(epoch: int, cfg: AvatarConfig) -> tuple[float, float]:
    """(w_normal, w_rgl) at ``epoch`` (method §4.6 ``adjust_loss_weights``, identical to POP).

    w_rgl decays by 0.85 every ``decay_every`` epochs from ``decay_start``; the normal loss is at
    1e-6 × its weight before ``normal_start_epoch``, then rises by 1.05 every ``rise_every`` epochs.
    """
    w_r = cfg.w_rgl
    if epoch >= cfg.decay_start:
        w_r = cfg.w_rgl * 0.85 ** ((epoch - cfg.decay_start) // cfg.decay_every)
    if epoch >= cfg.normal_start_epoch:
        w_n = cfg.w_normal * 1.05 ** ((epoch - cfg.normal_start_epoch) // cfg.rise_every)
    else:
        w_n = cfg.w_normal * 1e-6
    return w_n, w_r


def avatar_losses(out: AvatarOutput, g: Tensor, scans: Sequence[tuple[Tensor, Tensor]],
                  cfg: AvatarConfig, epoch: int) -> LossTerms:
    """The weighted total loss of a batch (method §4.6).

    Args:
        out: the forward's output for B items.
        g: (B, C, N) the batch's geometric features (latent regulariser).
        scans: B (points (M_b, 3), normals (M_b, 3)) GT pairs, translation removed.
        cfg: weights and schedules.
        epoch: current epoch (0-based) for the schedules.
    """
    terms = [point_losses(out.x[b], out.n[b], p, n) for b, (p, n) in enumerate(scans)]
    num_gt = sum(t.num_gt for t in terms)
    num_pred = sum(t.num_pred for t in terms)
    s2m = torch.stack([t.s2m for t in terms]).sum() / num_gt
    m2s = torch.stack([t.m2s for t in terms]).sum() / num_pred
    normal = torch.stack([t.normal for t in terms]).sum() / (3 * num_pred)
    rgl = (out.residual**2).mean()
    latent = (g**2).mean()
    predef = (out.delta**2).mean()
    w_n, w_r = loss_weights(epoch, cfg)
    total = (cfg.w_s2m * s2m + cfg.w_m2s * m2s + w_n * normal + w_r * rgl
             + cfg.w_latent * latent + (w_r / 5.0) * predef)
    return LossTerms(total, s2m, m2s, normal, rgl, latent, predef)
