"""A learned forward skinning field and differentiable canonical correspondences (SNARF, method §7.1).

SNARF replaces FITE's fixed diffused field by an MLP w_φ(x_c) (4 × 128 Softplus layers, one logit per
bone, soft-blend × 20 and a softmax over bones) trained jointly with the occupancy network. A posed
point's canonical correspondence x_c solves f(x_c; φ) = Σ_j w_φ,j(x_c) B_j [x_c; 1] = x_d; it is found
by the same multi-start Broyden search as FITE's (:func:`fite.template.correspondence.broyden`), and its
gradient with respect to φ follows from the implicit function theorem: f(x_c(φ); φ) = x_d for all φ
gives dx_c/dφ = −J⁻¹ ∂f/∂φ with J = ∂f/∂x_c. :func:`differentiable_correspondences` returns
x̂_c − J⁻¹ (f(x̂_c; φ) − sg[f(x̂_c; φ)]) (sg: stop-gradient), whose value is the root x̂_c and whose
gradient is exactly that. The bootstrap losses of SNARF's first epoch (bone occupancy, weights towards
the body's) are :func:`bone_points` and :func:`weight_prior_loss`.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from fite.template.correspondence import broyden

__all__ = ["SkinningNetwork", "skin_forward", "spatial_jacobian", "differentiable_correspondences",
           "bone_points", "weight_prior_loss"]


class SkinningNetwork(nn.Module):
    """Skinning weights of canonical points: an MLP, soft-blend × ``soft_blend``, softmax over bones.

    Args:
        num_joints: J, the body's bones.
        width, depth: hidden layers (SNARF: 4 × 128, Softplus β = 100).
        soft_blend: the logits' scale before the softmax (SNARF: 20).
        centre, scale: canonical inputs are fed as (x − centre) · scale.
    """

    def __init__(self, num_joints: int, *, width: int = 128, depth: int = 4, soft_blend: float = 20.0,
                 centre: Tensor | None = None, scale: float = 1.0) -> None:
        super().__init__()
        dims = [3] + [int(width)] * int(depth)
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True))
        self.out = nn.Linear(dims[-1], int(num_joints))
        self.act = nn.Softplus(beta=100)
        self.soft_blend = float(soft_blend)
        self.num_joints = int(num_joints)
        self.register_buffer("centre", torch.zeros(3) if centre is None else centre.detach().reshape(3).float())
        self.scale = float(scale)

    def forward(self, x: Tensor) -> Tensor:
        """(P, 3) canonical points → (P, J) weights (non-negative, summing to one)."""
        h = (x - self.centre.to(x.dtype)) * self.scale
        for layer in self.hidden:
            h = self.act(layer(h))
        return F.softmax(self.soft_blend * self.out(h), dim=-1)

    def query(self, x: Tensor) -> Tensor:
        """Weights without gradients, in the interface of the Broyden search (``FieldSampler.query``)."""
        with torch.no_grad():
            return self(x.to(self.centre.dtype)).to(x.dtype)


def skin_forward(net: SkinningNetwork, x_c: Tensor, B: Tensor) -> Tensor:
    """f(x_c; φ) = Σ_j w_j(x_c) B_j [x_c; 1] for (P, 3) points with per-point (P, J, 4, 4) transforms or
    shared (J, 4, 4) ones."""
    w = net(x_c)  # (P, J)
    T = torch.einsum("pj,jab->pab", w, B) if B.ndim == 3 else torch.einsum("pj,pjab->pab", w, B)
    return (T[:, :3, :3] @ x_c[:, :, None])[..., 0] + T[:, :3, 3]


def spatial_jacobian(net: SkinningNetwork, x_c: Tensor, B: Tensor) -> Tensor:
    """(P, 3, 3) ∂f/∂x_c at each point, by reverse-mode autograd (three backward passes), detached."""
    with torch.enable_grad():
        x = x_c.detach().requires_grad_(True)
        f = skin_forward(net, x, B)
        rows = [torch.autograd.grad(f[:, a].sum(), x, retain_graph=a < 2)[0] for a in range(3)]
    return torch.stack(rows, 1).detach()


def differentiable_correspondences(net: SkinningNetwork, x_d: Tensor, B: Tensor, x0: Tensor, *,
                                   max_iterations: int = 50, convergence: float = 1e-5,
                                   divergence: float = 1.0) -> tuple[Tensor, Tensor]:
    """Canonical correspondences of posed points through the learned skinning, differentiable in φ.

    Args:
        net: the skinning network.
        x_d: (P, 3) posed points (no translation), one problem per row.
        B: (J, 4, 4) canonical→posed bone transforms of the frame (shared by all rows).
        x0: (P, 3) Broyden starts (e.g. a joint's inverse rigid transform of x_d).

    Returns:
        x_c (P, 3): the roots, carrying the implicit-function gradient with respect to the network's
        parameters (not with respect to x_d or B); valid (P,) bool: converged below ``convergence``.
    """
    Bf = B.detach().reshape(1, B.shape[0], 16).to(x_d.dtype)
    frame = torch.zeros(len(x_d), dtype=torch.int64, device=x_d.device)
    x_hat, valid, _, _ = broyden(net, x_d.detach(), x0.detach(), Bf, frame, max_iterations=max_iterations,
                                 convergence=convergence, divergence=divergence)
    if not torch.is_grad_enabled():  # evaluation: the root itself, no Jacobian needed
        return x_hat, valid
    J = spatial_jacobian(net, x_hat, B.detach())
    Jinv = torch.linalg.inv(torch.where(valid[:, None, None], J, torch.eye(3, dtype=J.dtype, device=J.device)))
    f = skin_forward(net, x_hat, B.detach())
    correction = -(Jinv @ (f - f.detach())[:, :, None])[..., 0]
    return x_hat + correction, valid


def bone_points(joints: Tensor, parents: Tensor, per_bone: int = 5) -> tuple[Tensor, Tensor]:
    """Points along every bone (parent joint to child joint, ``per_bone`` evenly inside each segment) and
    the bone (the parent joint) each belongs to: SNARF's bone-occupancy targets (occupied) and the
    one-hot targets of its weight bootstrap. (J, 3) canonical joints → (K, 3), (K,) int64."""
    child = torch.arange(len(parents), device=joints.device)[parents >= 0]
    par = parents[parents >= 0].to(torch.int64)
    t = (torch.arange(per_bone, dtype=joints.dtype, device=joints.device) + 0.5) / per_bone
    pts = joints[par][:, None] + t[None, :, None] * (joints[child] - joints[par])[:, None]
    return pts.reshape(-1, 3), par.repeat_interleave(per_bone)


def weight_prior_loss(net: SkinningNetwork, x_c: Tensor, target: Tensor) -> Tensor:
    """Mean squared difference between the predicted weights at (P, 3) canonical points and (P, J)
    target weights (the body's own at its canonical vertices): SNARF's bootstrap towards the body."""
    return ((net(x_c) - target.to(x_c.dtype)) ** 2).sum(-1).mean()
