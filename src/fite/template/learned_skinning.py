"""A learned forward skinning field and differentiable canonical correspondences (SNARF, method §7.1).

SNARF replaces FITE's fixed diffused field by an MLP w_φ(x_c) (4 × 128 Softplus layers, J + 1 logits,
soft-blend × 20 and a hierarchical softmax over the kinematic tree, :func:`hierarchical_softmax`) trained
jointly with the occupancy network. A posed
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

__all__ = ["SOFTMAX_MODES", "hierarchical_softmax", "tree_ancestry", "SkinningNetwork", "skin_forward", "spatial_jacobian", "differentiable_correspondences",
           "bone_points", "weight_prior_loss"]


SOFTMAX_MODES = ("hierarchical", "flat")


def hierarchical_softmax(logits: Tensor, parents: Tensor, ancestry: Tensor | None = None) -> Tensor:
    """Weights over the kinematic tree: (P, ≥J) logits → (P, J), non-negative, rows summing to one.

    The whole weight starts at the root; each joint j with children keeps a share 1 − σ(z_j) of what
    reaches it and passes σ(z_j) on, split between its children by a softmax of their logits; a leaf
    keeps all it gets. So a point's weight concentrates along one path of the tree from the start,
    which is what SNARF adopts it for (faster convergence than a flat softmax). Columns beyond J (SNARF's
    spare output) are not read. Computed in log space, one matrix product over the tree's paths
    (``ancestry``: :func:`tree_ancestry` of ``parents``, computed here when not given).
    """
    J = len(parents)
    z = logits[:, :J]
    par = parents.to(torch.int64).to(z.device)
    child = torch.nonzero(par >= 0)[:, 0]
    has_child = torch.zeros(J, dtype=torch.bool, device=z.device)
    has_child[par[child]] = True
    # log of each non-root joint's share among its siblings (softmax within the group of one parent)
    zc = z[:, child]
    group = par[child].expand(len(z), -1)
    gmax = torch.full_like(z, -torch.inf).scatter_reduce(1, group, zc, "amax", include_self=True)
    shifted = zc - gmax.gather(1, group).detach()
    gsum = torch.zeros_like(z).scatter_add(1, group, shifted.exp())
    log_share = shifted - gsum.gather(1, group).log()
    step = torch.zeros_like(z)
    step[:, child] = F.logsigmoid(z[:, par[child]]) + log_share
    A = tree_ancestry(parents) if ancestry is None else ancestry
    log_reach = step @ A.to(z)  # Σ over the path root → j of each step's log share
    keep = torch.where(has_child, F.logsigmoid(-z), torch.zeros_like(z))
    return (log_reach + keep).exp()


def tree_ancestry(parents: Tensor) -> Tensor:
    """(J, J) 0/1 matrix A[k, j] = 1 where k is j or one of its ancestors (parents precede children)."""
    J = len(parents)
    A = torch.eye(J, dtype=torch.float64)
    for j in range(J):  # over joints, once per network
        p = int(parents[j])
        if p >= 0:
            A[:, j] += A[:, p]
    return A


class SkinningNetwork(nn.Module):
    """Skinning weights of canonical points: an MLP, soft-blend × ``soft_blend``, a softmax over bones.

    Args:
        num_joints: J, the body's bones.
        width, depth: hidden layers (SNARF: 4 × 128, Softplus β = 100).
        soft_blend: the logits' scale before the softmax (SNARF: 20).
        centre, scale: canonical inputs are fed as (x − centre) · scale.
        parents: (J,) the kinematic tree; given, the network has J + 1 outputs (SNARF's 25 for SMPL's 24
            bones) and a :func:`hierarchical_softmax`; None: J outputs and a flat softmax.
    """

    def __init__(self, num_joints: int, *, width: int = 128, depth: int = 4, soft_blend: float = 20.0,
                 centre: Tensor | None = None, scale: float = 1.0, parents: Tensor | None = None) -> None:
        super().__init__()
        dims = [3] + [int(width)] * int(depth)
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True))
        self.out = nn.Linear(dims[-1], int(num_joints) + (parents is not None))
        self.act = nn.Softplus(beta=100)
        self.soft_blend = float(soft_blend)
        self.num_joints = int(num_joints)
        self.register_buffer("centre", torch.zeros(3) if centre is None else centre.detach().reshape(3).float())
        self.hierarchical = parents is not None
        if parents is not None and len(parents) != self.num_joints:
            raise ValueError(f"parents has {len(parents)} entries; expected {self.num_joints}")
        tree = torch.zeros(0, dtype=torch.int64) if parents is None else parents.detach().to(torch.int64).cpu()
        self.register_buffer("parents", tree, persistent=False)
        self.register_buffer("ancestry", tree_ancestry(tree).float() if parents is not None else torch.zeros(0),
                             persistent=False)
        self.scale = float(scale)

    def forward(self, x: Tensor) -> Tensor:
        """(P, 3) canonical points → (P, J) weights (non-negative, summing to one)."""
        h = (x - self.centre.to(x.dtype)) * self.scale
        for layer in self.hidden:
            h = self.act(layer(h))
        logits = self.soft_blend * self.out(h)
        if not self.hierarchical:
            return F.softmax(logits, dim=-1)
        return hierarchical_softmax(logits, self.parents, self.ancestry)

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
