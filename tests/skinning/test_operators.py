"""Operators of the skinning solve: stencils, trilinear data term, gradients (method §2.4, §2.6)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from fite.skinning import stencils, torch_ops
from fite.skinning.field import SkinningField
from fite.skinning.grid import GridSpec, build_data_term, trilinear_corners

ATOL_F32 = 1e-4  # float32 stencils on O(1..100) values


def _poly(R: int, f) -> np.ndarray:
    z, y, x = np.meshgrid(*(np.arange(R, dtype=np.float64),) * 3, indexing="ij")
    return f(x, y, z)


def test_laplacian_of_quadratic_is_exact_inside():
    R = 12
    g = _poly(R, lambda x, y, z: x**2 + 2 * y**2 - z**2 + x * y - 3 * z)[None].astype(np.float32)
    out = np.zeros_like(g)
    stencils.laplacian(g, out, 1.0)
    np.testing.assert_allclose(out[0, 1:-1, 1:-1, 1:-1], 4.0, atol=ATOL_F32 * 100)
    np.testing.assert_allclose(torch_ops.laplacian(torch.from_numpy(g)).numpy(), out, atol=1e-3)


def test_bilaplacian_of_cubic_vanishes_inside():
    R = 12
    f = lambda x, y, z: (x**3 - 2 * y**3 + x * y * z + z**2) / R**2  # noqa: E731
    g = _poly(R, f)[None].astype(np.float32)
    out, tmp = np.zeros_like(g), np.zeros_like(g)
    stencils.bilaplacian(g, out, tmp, 1.0)
    # Δf = (6x − 12y + 2)/R² exactly; Δ of that is 0 two cells away from the faces
    np.testing.assert_allclose(out[0, 2:-2, 2:-2, 2:-2], 0.0, atol=1e-3)
    t_out = torch_ops.bilaplacian(torch.from_numpy(g), 1.0).numpy()
    np.testing.assert_allclose(t_out, out, atol=1e-3)


def test_laplacian_is_symmetric_with_constant_null_space(rng):
    R = 9
    a = rng.standard_normal((2, R, R, R)).astype(np.float32)
    b = rng.standard_normal((2, R, R, R)).astype(np.float32)
    la, lb = np.zeros_like(a), np.zeros_like(b)
    stencils.laplacian(a, la, 1.0)
    stencils.laplacian(b, lb, 1.0)
    np.testing.assert_allclose(stencils.dot_channels(la, b), stencils.dot_channels(a, lb), rtol=1e-4)
    ones = np.ones((1, R, R, R), dtype=np.float32)
    lo = np.zeros_like(ones)
    stencils.laplacian(ones, lo, 1.0)
    assert np.abs(lo).max() == 0.0
    diag = stencils.bilaplacian_diagonal((R, R, R))
    assert diag[4, 4, 4] == 42.0 and diag[0, 0, 0] == 12.0  # deg² + deg for deg 6 and 3


def test_trilinear_scatter_gather_adjoint(rng):
    R = 10
    s = rng.uniform(0.5, R - 1.5, size=(50, 3))
    flat, w, _ = trilinear_corners(s, R)
    A = sp.csr_matrix((w.ravel(), (np.repeat(np.arange(50), 8), flat.ravel())), shape=(50, R**3))
    x = rng.standard_normal(R**3)
    y = rng.standard_normal(50)
    gather = (x[flat] * w).sum(1)  # naive gather
    scatter = np.zeros(R**3)
    np.add.at(scatter, flat, w * y[:, None])  # naive scatter
    np.testing.assert_allclose(A @ x, gather, atol=1e-12)
    np.testing.assert_allclose(gather @ y, x @ scatter, rtol=1e-12)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)


def test_data_term_matches_dense_normal_equations(rng):
    spec = GridSpec(np.zeros(3), 1.0, 8)
    pts = rng.uniform(-0.3, 0.3, size=(20, 3))
    vals = rng.uniform(0, 1, size=(20, 2))
    grads = rng.standard_normal((20, 2, 3))
    om = rng.uniform(0.5, 1.5, size=20)
    d = build_data_term(spec, pts, vals, grads, om, value_weight=2.0, gradient_weight=0.3)
    flat, w, dw = trilinear_corners(spec.to_index(pts), 8)
    A = np.zeros((20, 512))
    G = np.zeros((3, 20, 512))
    for n in range(20):
        for k in range(8):
            A[n, flat[n, k]] += w[n, k]
            G[:, n, flat[n, k]] += dw[n, k]
    M = 2.0 * A.T @ np.diag(om) @ A + 0.3 * sum(G[a].T @ np.diag(om) @ G[a] for a in range(3))
    rhs = 2.0 * A.T @ (om[:, None] * vals) + 0.3 * sum(
        G[a].T @ (om[:, None] * spec.spacing * grads[:, :, a]) for a in range(3)
    )
    np.testing.assert_allclose(d.matrix.toarray(), M[np.ix_(d.voxels, d.voxels)], atol=1e-12)
    np.testing.assert_allclose(d.rhs, rhs[d.voxels], atol=1e-12)


def _field(grid: torch.Tensor) -> SkinningField:
    J = grid.shape[0]
    return SkinningField(
        grid=grid, bbox=torch.tensor([[-0.5, -0.4, -0.3], [0.5, 0.5, 0.2]], dtype=torch.float64),
        canonical_pose=torch.zeros(J, 3, dtype=torch.float64), body_hash="x", leg_angle_deg=15.0,
        joint_names=tuple(f"j{i}" for i in range(J)),
    )


def test_field_gradient_matches_finite_differences(rng):
    f = _field(torch.from_numpy(rng.uniform(0, 1, size=(3, 10, 10, 10))))
    x = torch.from_numpy(rng.uniform(-0.4, 0.4, size=(40, 3)))
    w, dw = f.gradient(x)
    assert w.shape == (40, 3) and dw.shape == (40, 3, 3) and w.dtype == torch.float64
    np.testing.assert_allclose(w.numpy(), f.query(x).numpy(), atol=1e-10)
    eps = 1e-6
    for a in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[a] = eps
        fd = (f.query(x + e) - f.query(x - e)) / (2 * eps)
        np.testing.assert_allclose(dw[:, :, a].numpy(), fd.numpy(), atol=1e-4)
    # autograd through grid_sample agrees with the analytic gradient
    xr = x.clone().requires_grad_(True)
    f.query(xr)[:, 1].sum().backward()
    np.testing.assert_allclose(xr.grad.numpy(), dw[:, 1].numpy(), atol=1e-6)


def test_query_reads_cell_centres_exactly_and_clamps(rng):
    g = torch.from_numpy(rng.uniform(0, 1, size=(2, 6, 6, 6)))
    f = _field(g)
    spec = GridSpec(f.centre.numpy(), f.side, 6)
    idx = np.array([[1, 2, 3], [0, 5, 4]])
    x = spec.lower + (idx + 0.5) * spec.spacing
    got = f.query(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(got, g[:, idx[:, 2], idx[:, 1], idx[:, 0]].T.numpy(), atol=1e-12)
    far = f.query(torch.tensor([[10.0, 0.0, 0.0]], dtype=torch.float64))
    edge = f.query(torch.tensor([[f.side / 2 + f.centre[0].item() - 1e-9, 0.0, 0.0]],
                                dtype=torch.float64))
    np.testing.assert_allclose(far.numpy(), edge.numpy(), atol=1e-6)
