"""Novel-scan fitting: a new outfit's geometric features from one scan, networks frozen (method §7.2).

POP's single-scan recipe: freeze the networks (eval mode, BN running statistics), optimise only the
new outfit's features against one scan with Adam (lr 5e-4, ÷10 after half the iterations) and the
loss weights of the final training epoch, then animate with any pose. FITE's features are indexed by
each template's own points, so POP's "mean of the trained maps" has no meaning here: the features are
initialised by nearest-neighbour transfer in canonical space from the trained subjects' points
(``nearest``: the nearest point over all subjects; ``mean``: the average of each subject's nearest;
``zeros``: no transfer, for comparison).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
from torch import Tensor

from fite.avatar.config import AvatarConfig
from fite.avatar.losses import avatar_losses
from fite.avatar.methods import AvatarNetworks, MethodSubject
from fite.avatar.model import SubjectData, prepare_inputs
from fite.avatar.train import TrainFrame
from fite.errors import ConfigError
from fite.geometry.knn import KDTree

log = logging.getLogger(__name__)

__all__ = ["transfer_features", "FitResult", "fit_features"]


def transfer_features(points: Tensor, trained: list[SubjectData], features: Tensor, *,
                      mode: str = "nearest") -> Tensor:
    """Initial features of a new template by canonical nearest-neighbour transfer.

    Args:
        points: (N, 3) float canonical points of the new template.
        trained: the S trained subjects.
        features: (S, C, N') their features.
        mode: ``nearest``, ``mean`` or ``zeros``.

    Returns:
        (C, N) float32 features.
    """
    C = features.shape[1]
    q = points.detach().cpu().double().numpy()
    if mode == "zeros":
        return torch.zeros(C, len(points))
    if mode == "nearest":
        ref = torch.cat([sd.points for sd in trained]).double().numpy()
        _, idx = KDTree(ref).query(q)
        flat = features.detach().transpose(1, 2).reshape(-1, C)  # (S·N', C)
        return flat[torch.from_numpy(idx)].T.contiguous().float()
    if mode == "mean":
        out = torch.zeros(C, len(points))
        for s, sd in enumerate(trained):
            _, idx = KDTree(sd.points.double().numpy()).query(q)
            out += features[s].detach()[:, torch.from_numpy(idx)]
        return out / len(trained)
    raise ConfigError(f"fit_init {mode!r}: expected 'nearest', 'mean' or 'zeros'")


@dataclass(frozen=True)
class FitResult:
    """Fitted features and the loss per iteration.

    Attributes:
        g: (C, N) float32 features of the new outfit.
        losses: per-iteration total loss.
        s2m: per-iteration scan-to-model term (m²).
    """

    g: Tensor
    losses: list
    s2m: list


def fit_features(model: AvatarNetworks, sd: MethodSubject, scan: TrainFrame, g0: Tensor,
                 cfg: AvatarConfig, *, iterations: int | None = None, progress: bool = False
                 ) -> FitResult:
    """Optimise only ``g`` so the frozen avatar of ``sd`` at the scan's pose matches the scan.

    Args:
        model: the trained networks (left frozen and in eval mode).
        sd: the new outfit's subject data (its own template).
        scan: the one scan (points with translation removed, normals, pose).
        g0: (C, N) initial features (:func:`transfer_features`).
        cfg: loss weights; ``fit_iterations``, ``fit_lr``.
        iterations: overrides ``cfg.fit_iterations``.
        progress: show a progress bar.
    """
    from tqdm import tqdm

    iterations = cfg.fit_iterations if iterations is None else iterations
    model.eval()
    dev = next(model.parameters()).device  # the fit runs there; the result comes back to the CPU
    sd, scan, g0 = sd.to(dev), scan.to(dev), g0.to(dev)
    for p in model.parameters():
        p.requires_grad_(False)
    g = torch.nn.Parameter(g0.detach().clone().float()[None])  # (1, C, N)
    opt = torch.optim.Adam([g], lr=cfg.fit_lr)
    posmaps, grid, p, M = prepare_inputs([sd], [0], scan.pose[None])
    gt = [(scan.points, scan.normals)]
    final_epoch = max(cfg.epochs - 1, 0)
    losses, s2m = [], []
    try:
        for it in tqdm(range(iterations), disable=not progress, desc="fite fit", unit="it"):
            if it == iterations // 2:
                for group in opt.param_groups:
                    group["lr"] = cfg.fit_lr / 10.0
            out = model(posmaps, grid, g, p, M)
            terms = avatar_losses(out, g, gt, cfg, final_epoch)
            opt.zero_grad(set_to_none=True)
            terms.total.backward()
            opt.step()
            losses.append(float(terms.total.detach()))
            s2m.append(float(terms.s2m.detach()))
    finally:
        for q in model.parameters():
            q.requires_grad_(True)
    return FitResult(g.detach()[0].cpu().clone(), losses, s2m)
