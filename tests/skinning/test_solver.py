"""The diffused-skinning solve on small bodies: analytic sphere, invariants, numba vs torch."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

from fite.body import SkinnedBody
from fite.geometry.mesh import vertex_normals
from fite.skinning import SkinningConfig, solve_skinning_field
from fite.skinning.solver import _normal_ratio, cascade_levels
from fite.skinning.surface import face_weight_gradients, surface_gradients

SMALL = SkinningConfig(resolution=32, coarsest_resolution=16)


def _sphere_body(radius: float = 0.5) -> SkinnedBody:
    """Icosphere with w_pelvis = (1 + x/r)/2, w_left_hip = (1 − x/r)/2 and an empty right hip."""
    m = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    v = np.asarray(m.vertices)
    w = np.stack([(1 + v[:, 0] / radius) / 2, (1 - v[:, 0] / radius) / 2, 0 * v[:, 0]], axis=1)
    return SkinnedBody(
        vertices=torch.from_numpy(v), faces=torch.from_numpy(np.asarray(m.faces, dtype=np.int64)),
        weights=torch.from_numpy(w), joints=torch.zeros(3, 3, dtype=torch.float64),
        parents=torch.tensor([-1, 0, 0]), joint_names=("pelvis", "left_hip", "right_hip"),
        tpose=torch.zeros(3, 3, dtype=torch.float64), source=json.dumps({"model": "sphere"}),
    ).validate()


@pytest.fixture(scope="module")
def tiny_result(tiny):
    return solve_skinning_field(tiny, SMALL)


def test_cascade_levels():
    assert cascade_levels(256, 16) == [16, 32, 64, 128, 256]
    assert cascade_levels(48, 16) == [24, 48]
    assert cascade_levels(20, 32) == [20]


def test_sphere_reproduces_linear_weights():
    body = _sphere_body()
    res = solve_skinning_field(body, SkinningConfig(resolution=32, leg_angle_deg=0.0))
    f = res.field
    assert f.grid.shape == (3, 32, 32, 32) and f.grid.dtype == torch.float32
    assert res.stats.surface_error_vertices < 0.01
    assert res.stats.surface_error_samples < 0.01
    # inside, the weights stay a smooth blend: symmetric in x, monotone along x
    x = torch.linspace(-0.4, 0.4, 9, dtype=torch.float64)
    pts = torch.stack([x, 0 * x, 0 * x], 1)
    w = f.query(pts).numpy()
    assert np.all(np.diff(w[:, 0]) > 0) and abs(w[4, 0] - 0.5) < 0.02
    np.testing.assert_allclose(w[:, 0], (1 + x.numpy() / 0.5) / 2, atol=0.1)
    assert np.abs(w[:, 2]).max() < 1e-3  # the empty channel stays empty


def test_invariants(tiny_result):
    g = tiny_result.field.grid
    assert not torch.isnan(g).any()
    assert float(g.min()) >= 0.0 and float(g.max()) <= 1.0
    np.testing.assert_allclose(g.sum(0).numpy(), 1.0, atol=1e-5)
    s = tiny_result.stats
    assert s.surface_error_vertices < 0.02 and s.levels == (16, 32)


@pytest.mark.slow
def test_numba_and_torch_paths_agree(tiny):
    cfg = SkinningConfig(resolution=24, coarsest_resolution=12, fine_max_iterations=20)
    n = solve_skinning_field(tiny, cfg)
    t = solve_skinning_field(tiny, SkinningConfig(**{**cfg.__dict__, "backend": "torch"}))
    np.testing.assert_allclose(t.field.grid.numpy(), n.field.grid.numpy(), atol=2e-4)
    assert t.stats.iterations == n.stats.iterations


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_matches_cpu(tiny, tiny_result):  # pragma: no cover - GPU only
    t = solve_skinning_field(tiny.to("cuda"), SMALL)
    assert t.field.grid.device.type == "cuda"
    np.testing.assert_allclose(t.field.grid.cpu().numpy(), tiny_result.field.grid.numpy(), atol=5e-4)


def test_fite_estimator_is_about_half_lstsq():
    body = _sphere_body()
    v, f, w = (body.vertices.numpy(), body.faces.numpy(), body.weights.numpy())
    g_ls = surface_gradients(v, f, w, estimator="lstsq")
    g_fi = surface_gradients(v, f, w, estimator="fite")
    n = vertex_normals(v, f)
    exact = np.array([1.0, 0, 0]) / (2 * 0.5)
    exact = exact - (n @ exact)[:, None] * n  # tangential part of ∇((1 + x/r)/2)
    np.testing.assert_allclose(g_ls[:, 0], exact, atol=0.05)
    assert np.abs((g_ls[:, 0] * n).sum(1)).max() < 1e-9  # no normal component
    ratio = np.linalg.norm(g_fi[:, 0], axis=1).mean() / np.linalg.norm(exact, axis=1).mean()
    assert 0.4 < ratio < 0.6


def test_face_weight_gradients_are_projected_linear_gradients():
    # a linear function restricted to a triangle's plane is linear there, so the face gradient is
    # exactly the 3-D gradient projected on the plane
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    g3 = np.array([[0.7, -1.1, 2.0], [0.0, 0.0, 3.0]])  # two channels
    w = v @ g3.T + 0.2
    n = np.asarray(m.face_normals)
    expected = g3[None] - np.einsum("jd,fd->fj", g3, n)[:, :, None] * n[:, None, :]
    np.testing.assert_allclose(face_weight_gradients(v, f, w), expected, atol=1e-9)


def test_normal_ratio_separates_normal_from_tangential():
    normals = np.tile([[0.0, 0.0, 1.0]], (4, 1))
    grad = np.tile([[[0.3, 0.4, 0.05]]], (4, 1, 1))  # (N, J=1, 3)
    tangential = np.tile([[[0.3, 0.4, 0.0]]], (4, 1, 1))
    assert _normal_ratio(grad, normals, tangential) == pytest.approx(0.05 / 0.5)
