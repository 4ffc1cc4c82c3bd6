"""Shape spaces: the linear one against its definition (and SMPL's joint regressor), anny's against
its own body builder, and the gradients body fitting relies on against finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fite.body.shape_space import AnnyShapeSpace, LinearShapeSpace, body_height
from fite.body.smpl import SmplModel
from fite.testing import smpl_like_body


def _fake_smpl(num_betas: int = 4) -> SmplModel:
    body = smpl_like_body()
    V, J = body.num_vertices, body.num_joints
    rng = np.random.default_rng(0)
    reg = rng.random((J, V)) * (rng.random((J, V)) < 0.02)
    reg[np.arange(J), rng.integers(0, V, J)] += 1.0
    reg /= reg.sum(1, keepdims=True)
    return SmplModel(v_template=body.vertices.numpy(), shapedirs=0.01 * rng.standard_normal((V, 3, num_betas)),
                     posedirs=None, J_regressor=reg, weights=body.weights.numpy(), parents=body.parents.numpy(),
                     faces=body.faces.numpy(), kind="smpl", path="SMPL_NEUTRAL.npz")


def test_linear_space_follows_its_definition_and_smpl_regressor():
    model = _fake_smpl()
    space = LinearShapeSpace.from_smpl(model, num_betas=3)
    assert space.dim == 3
    u = torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64)
    v, j = space.rest(u)
    expect_v = model.v_template + model.shapedirs[:, :, :3] @ u.numpy()
    assert np.allclose(v.numpy(), expect_v, atol=1e-12)
    assert np.allclose(j.numpy(), model.J_regressor @ expect_v, atol=1e-12)  # joints regressed from the shape
    body = space.body(u)
    assert torch.allclose(body.vertices, v) and torch.allclose(body.joints, j)
    assert body.source_info["betas"] == pytest.approx(u.tolist())
    assert float(space.prior(u)) == pytest.approx(5.25)


def test_fixed_space_has_no_parameters():
    body = smpl_like_body()
    space = LinearShapeSpace.fixed(body)
    assert space.dim == 0 and space.body(space.initial()) is body
    v, j = space.rest(space.initial())
    assert torch.equal(v, body.vertices) and torch.equal(j, body.joints)


def test_body_height_is_the_vertical_extent():
    v = torch.tensor([[0.0, -0.1, 0.0], [0.3, 1.6, 0.0], [0.1, 0.4, 0.2]], dtype=torch.float64, requires_grad=True)
    h = body_height(v)
    h.backward()
    assert float(h.detach()) == pytest.approx(1.7)
    assert v.grad[:, 1].tolist() == [-1.0, 1.0, 0.0]


def test_anny_space_matches_its_builder_and_finite_differences(anny_body):
    space = AnnyShapeSpace({"gender": 1.0, "age": 2 / 3}, fitted=("height", "weight"))
    u0 = space.initial()
    v, j = space.rest(u0)
    assert torch.allclose(v, anny_body.vertices, atol=1e-9) and torch.allclose(j, anny_body.joints, atol=1e-9)
    u = torch.tensor([0.8, -0.5], dtype=torch.float64)
    body = space.body(u)
    v, j = space.rest(u)
    assert torch.allclose(body.vertices, v, atol=1e-9) and torch.allclose(body.joints, j, atol=1e-9)
    assert space.describe(u)["phenotype"]["height"] == pytest.approx(float(torch.sigmoid(u[0])), abs=1e-6)
    # d(height)/du by autograd against central differences: what fitting a given height uses
    uu = u.clone().requires_grad_(True)
    body_height(space.rest(uu)[0]).backward()
    eps = 1e-4
    fd = [(float(body_height(space.rest(u + eps * e)[0])) - float(body_height(space.rest(u - eps * e)[0]))) / (2 * eps)
          for e in torch.eye(2, dtype=torch.float64)]
    assert np.allclose(uu.grad.numpy(), fd, rtol=1e-4, atol=1e-7)
    assert fd[0] > 0.01  # a taller phenotype is taller: the check is not vacuous
