"""Learned forward skinning (SNARF): the implicit-function gradient of the correspondences against
central finite differences of re-solved roots, the spatial Jacobian against finite differences, the
hierarchical softmax against a joint-by-joint walk down the tree, and the bootstrap targets against
their definitions."""

from __future__ import annotations

import math

import pytest
import torch

from fite.body import axis_angle_to_matrix
from fite.template.learned_skinning import (
    SkinningNetwork,
    bone_points,
    differentiable_correspondences,
    hierarchical_softmax,
    skin_forward,
    spatial_jacobian,
    weight_prior_loss,
)


def _bones(J: int, seed: int) -> torch.Tensor:
    """(J, 4, 4) float64 rigid transforms: small random rotations and offsets."""
    g = torch.Generator().manual_seed(seed)
    R = axis_angle_to_matrix(0.4 * torch.randn(J, 3, generator=g, dtype=torch.float64))
    B = torch.eye(4, dtype=torch.float64).repeat(J, 1, 1)
    B[:, :3, :3] = R
    B[:, :3, 3] = 0.05 * torch.randn(J, 3, generator=g, dtype=torch.float64)
    return B


TREE = torch.tensor([-1, 0, 0, 1, 1, 2, 0])
"""A root with three children, one of them with two children (leaves), one with one."""


def _net(J: int = 3, *, hierarchical: bool = False) -> SkinningNetwork:
    torch.manual_seed(0)
    parents = TREE[:J] if hierarchical else None
    return SkinningNetwork(J, width=16, depth=2, soft_blend=5.0, scale=2.0, parents=parents).double()


def _walk(z: torch.Tensor, parents: list[int]) -> torch.Tensor:
    """The hierarchical softmax's definition, one point and one joint at a time."""
    J = len(parents)
    children = {j: [c for c in range(J) if parents[c] == j] for j in range(J)}
    w = torch.zeros(J, dtype=z.dtype)
    reach = {0: 1.0}
    for j in range(J):  # parents precede children
        kids = children[j]
        if not kids:
            w[j] = reach[j]
            continue
        go = torch.sigmoid(z[j])
        w[j] = reach[j] * (1 - go)
        share = torch.softmax(z[kids], 0)
        for c, sh in zip(kids, share, strict=True):
            reach[c] = reach[j] * go * sh
    return w


@pytest.mark.parametrize("hierarchical", [False, True])
def test_weights_are_a_partition_of_unity(hierarchical):
    net = _net(4 if not hierarchical else 7, hierarchical=hierarchical)
    w = net(torch.randn(50, 3, dtype=torch.float64))
    assert w.shape == (50, net.num_joints) and bool((w >= 0).all())
    assert torch.allclose(w.sum(1), torch.ones(50, dtype=torch.float64))
    assert net.out.out_features == net.num_joints + hierarchical  # SNARF's spare output


def test_hierarchical_softmax_matches_a_walk_down_the_tree():
    g = torch.Generator().manual_seed(3)
    z = 4.0 * torch.randn(20, len(TREE) + 1, generator=g, dtype=torch.float64)
    z[0, :] = 60.0  # large logits: the log-space form stays finite
    z[1, 1:4] = -80.0
    w = hierarchical_softmax(z, TREE)
    expect = torch.stack([_walk(zi, TREE.tolist()) for zi in z])
    assert torch.isfinite(w).all()
    assert torch.allclose(w, expect, rtol=1e-10, atol=1e-14)
    zz = z[:3].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: hierarchical_softmax(t, TREE), (zz,))


def test_spatial_jacobian_matches_finite_differences():
    net, B = _net(), _bones(3, 1)
    x = 0.3 * torch.randn(20, 3, dtype=torch.float64)
    J = spatial_jacobian(net, x, B)
    h = 1e-6
    fd = torch.stack([(skin_forward(net, x + h * e, B) - skin_forward(net, x - h * e, B)) / (2 * h)
                      for e in torch.eye(3, dtype=torch.float64)], 2)
    assert torch.allclose(J, fd, rtol=1e-6, atol=1e-8)


def _roots(net: SkinningNetwork, x_d, B, x0):
    return differentiable_correspondences(net, x_d, B, x0, max_iterations=200, convergence=1e-12)


@pytest.mark.parametrize("seed,hierarchical", [(0, False), (1, False), (2, False), (0, True)])
def test_implicit_gradient_matches_finite_differences(seed, hierarchical):
    """d(x_c)/dφ along random parameter directions, IFT vs central differences (goal ≤ 1e-3 relative)."""
    net, B = _net(hierarchical=hierarchical), _bones(3, 10 + seed)
    g = torch.Generator().manual_seed(seed)
    x_true = 0.3 * torch.randn(30, 3, generator=g, dtype=torch.float64)
    with torch.no_grad():
        x_d = skin_forward(net, x_true, B)
    x0 = x_true + 0.01 * torch.randn(30, 3, generator=g, dtype=torch.float64)
    r = torch.randn(30, 3, generator=g, dtype=torch.float64)
    x_c, valid = _roots(net, x_d, B, x0)
    assert bool(valid.all()) and torch.allclose(x_c, x_true, atol=1e-9)  # the value is the root itself
    params = [p for p in net.parameters()]
    grads = torch.autograd.grad((x_c * r).sum(), params)
    eps = 1e-5
    for k in range(3):
        v = [torch.randn(p.shape, generator=g, dtype=torch.float64) for p in params]
        analytic = sum(float((gr * vv).sum()) for gr, vv in zip(grads, v, strict=True))
        losses = []
        for sign in (1.0, -1.0):
            with torch.no_grad():
                for p, vv in zip(params, v, strict=True):
                    p.add_(sign * eps * vv)
            losses.append(float((_roots(net, x_d, B, x0)[0].detach() * r).sum()))
            with torch.no_grad():
                for p, vv in zip(params, v, strict=True):
                    p.sub_(sign * eps * vv)
        numeric = (losses[0] - losses[1]) / (2 * eps)
        assert abs(analytic - numeric) <= 1e-3 * abs(numeric) + 1e-9, (k, analytic, numeric)
        assert abs(numeric) > 1e-3  # the direction moves the roots: the check is not vacuous


def test_gradient_flows_only_through_the_network():
    net, B = _net(), _bones(3, 5)
    x_true = 0.2 * torch.randn(10, 3, dtype=torch.float64)
    with torch.no_grad():
        x_d = skin_forward(net, x_true, B)
    x_d.requires_grad_(True)
    x_c, _ = _roots(net, x_d, B, x_true + 0.01)
    x_c.sum().backward()
    assert x_d.grad is None and all(p.grad is not None for p in net.parameters())


def test_bone_points_and_weight_prior():
    joints = torch.tensor([[0.0, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=torch.float64)
    parents = torch.tensor([-1, 0, 1])
    pts, bone = bone_points(joints, parents, per_bone=4)
    assert pts.shape == (8, 3) and bone.tolist() == [0] * 4 + [1] * 4
    assert torch.allclose(pts[:4, 1], torch.tensor([0.125, 0.375, 0.625, 0.875], dtype=torch.float64))
    assert torch.allclose(pts[4:, 0], torch.tensor([0.125, 0.375, 0.625, 0.875], dtype=torch.float64))
    net = _net(3)
    x = torch.randn(7, 3, dtype=torch.float64)
    target = torch.softmax(torch.randn(7, 3, dtype=torch.float64), 1)
    expect = ((net(x) - target) ** 2).sum(1).mean()
    assert math.isclose(float(weight_prior_loss(net, x, target)), float(expect), rel_tol=1e-12)
