"""Tests of fite.eval.metrics: analytic spheres, brute-force references, pymeshlab vs libigl paths."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from fite.errors import ConfigError, MeshError, NonFiniteError, ShapeError
from fite.eval.metrics import (
    PaperMetrics,
    PointMetrics,
    fast_chamfer,
    paper_metrics,
    paper_metrics_points,
    point_metrics,
)
from fite.geometry.knn import nearest
from fite.geometry.sampling import sample_surface

pytest.importorskip("igl")

RTOL_SPHERE = 0.02  # relative error allowed against the closed-form sphere Chamfer
RTOL_PATHS = 0.03  # pymeshlab vs libigl: independent Monte-Carlo samples, 50k-100k per mesh
ATOL_EXACT = 1e-12  # float64 distances between a sample and the face it was drawn on
RTOL_BRUTE = 1e-10  # KD-tree vs dense float64 distances: only summation order differs


def _sphere(subdiv: int = 5, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdiv)  # vertices lie exactly on the unit sphere
    return m.vertices * radius, m.faces.astype(np.int64)


def _bumpy(subdiv: int, amp: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A star-shaped blob: the unit sphere with a smooth random radial displacement."""
    v, f = _sphere(subdiv)
    r = np.random.default_rng(seed)
    k, phase = r.normal(size=(6, 3)), r.uniform(0, 2 * np.pi, 6)
    scale = 1 + amp * np.sin(2 * v @ k.T + phase).mean(1)
    return v * scale[:, None], f


def _diag(v: np.ndarray) -> float:
    return float(np.linalg.norm(v.max(0) - v.min(0)))


def _pymeshlab_or_skip() -> None:
    pytest.importorskip("pymeshlab")


# ---------------------------------------------------------------------------------------- paper


@pytest.mark.parametrize("method", ["kdtree", "pymeshlab"])
def test_identical_meshes_give_zero(method):
    if method == "pymeshlab":
        _pymeshlab_or_skip()
    v, f = _bumpy(4, 0.1, 0)
    m = paper_metrics(v, f, v, f, num_samples=20_000, method=method)
    assert isinstance(m, PaperMetrics) and m.method == method
    # Both paths give ~1e-33 here: each sample lies on the face it is measured against.
    assert m.chamfer <= ATOL_EXACT
    assert m.hausdorff <= 1e-6
    assert m.cos_sim >= 0.999
    assert m.num_samples_gt == m.num_samples_pred == 20_000
    assert m.diag_gt == m.diag_pred == pytest.approx(_diag(v))


def _sphere_bounds(v_in, f_in, scale):
    """Bounds on the Chamfer between a unit icosphere and the same icosphere scaled by ``scale``.

    Each face of the inner polytope lies in a plane at distance h_f from the centre, its scaled copy at
    scale·h_f. Both polytopes are convex and inscribed in spheres, and their faces are acute (so each
    face's circumcentre, the foot of the centre's perpendicular, is inside it). Hence:
      inner sample p on face f: the outer mesh is at least (scale−1)·h_min away (every outer face plane
      is), and at most (scale−1)·h_f (p + (scale−1)·c_f lies in the scaled face);
      outer sample q on face f: at least (scale−1)·h_f away (the inner polytope is behind face f's
      plane), and at most |q|·(scale−1)/scale ≤ (scale−1) (q/scale is on the inner face).
    So both one-way mean squared distances lie in [((scale−1)·h_min)², (scale−1)²].
    """
    tri = v_in[f_in]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    h = np.abs(np.einsum("ij,ij->i", tri[:, 0], n / np.linalg.norm(n, axis=1, keepdims=True)))
    d_lo, d_hi = (scale - 1) * h.min(), scale - 1
    w = 0.5 * (1 / _diag(v_in) ** 2 + 1 / _diag(v_in * scale) ** 2)
    return w * d_lo**2, w * d_hi**2


def test_concentric_spheres_match_closed_form_at_200k():
    v, f = _sphere(5)
    outer = v * 1.01
    m = paper_metrics(v, f, outer, f, num_samples=200_000, rng=1, method="kdtree")
    # Idealised closed form: d = 0.01 both ways, bbox diagonals 2√3 and 2.02√3.
    ideal = 0.5 * ((0.01 / (2 * np.sqrt(3))) ** 2 + (0.01 / (2.02 * np.sqrt(3))) ** 2)
    assert m.chamfer == pytest.approx(ideal, rel=RTOL_SPHERE)
    lo, hi = _sphere_bounds(v, f, 1.01)  # the polygonal mesh's exact bounds (tight: h_min ≈ 0.9997)
    assert lo <= m.chamfer <= hi
    assert m.diag_gt == pytest.approx(2 * np.sqrt(3)) and m.diag_pred == pytest.approx(
        2.02 * np.sqrt(3)
    )
    assert m.hausdorff <= 0.01 / m.diag_gt + ATOL_EXACT
    assert m.chamfer_x1e5 == pytest.approx(m.chamfer * 1e5)
    assert m.num_samples_gt == m.num_samples_pred == 200_000
    assert m.cos_sim > 0.9999


def test_concentric_spheres_pymeshlab():
    _pymeshlab_or_skip()
    v, f = _sphere(5)
    m = paper_metrics(v, f, v * 1.01, f, num_samples=50_000, method="pymeshlab")
    lo, hi = _sphere_bounds(v, f, 1.01)
    assert lo * (1 - 1e-5) <= m.chamfer <= hi * (1 + 1e-5)  # float32 distances in MeshLab


@pytest.mark.parametrize(
    "pair",
    [
        "bumpy",  # two random-perturbed icospheres
        "ellipsoid",  # a sphere vs a slightly deformed sphere
    ],
)
def test_kdtree_and_pymeshlab_paths_agree(pair):
    _pymeshlab_or_skip()
    if pair == "bumpy":
        (a_v, a_f), (b_v, b_f) = _bumpy(5, 0.05, 1), _bumpy(4, 0.05, 2)
    else:
        a_v, a_f = _sphere(5)
        b_v, b_f = a_v * np.array([1.03, 0.98, 1.0]) + np.array([0.01, 0.0, 0.0]), a_f
    k = paper_metrics(a_v, a_f, b_v, b_f, num_samples=100_000, rng=3, method="kdtree")
    p = paper_metrics(a_v, a_f, b_v, b_f, num_samples=100_000, rng=3, method="pymeshlab")
    for name in ("chamfer", "chamfer_gt_to_pred", "chamfer_pred_to_gt", "mean_gt_to_pred"):
        assert getattr(p, name) == pytest.approx(getattr(k, name), rel=RTOL_PATHS), name
    assert p.hausdorff == pytest.approx(k.hausdorff, rel=0.05)  # a max: noisier than the means
    assert p.cos_sim == k.cos_sim  # same rng: the normal samples are identical
    assert (p.diag_gt, p.diag_pred) == (k.diag_gt, k.diag_pred)


@pytest.mark.parametrize("method", ["kdtree", "pymeshlab"])
def test_max_dist_drops_far_samples_like_meshlab(method):
    if method == "pymeshlab":
        _pymeshlab_or_skip()
    v, f = _sphere(4)
    small = v * 0.2 + np.array([1.0, 0.0, 0.0])  # most of the GT is > ½ diag(pred) from it
    m = paper_metrics(v, f, small, f, num_samples=5000, method=method)
    assert 0.05 < m.num_samples_gt / 5000 < 0.1 and m.num_samples_pred == 5000
    assert m.mean_gt_to_pred * m.diag_gt <= 0.5 * _diag(small)
    full = paper_metrics(v, f, small, f, num_samples=5000, method=method, max_dist_frac=None)
    assert full.num_samples_gt == 5000 and full.chamfer > m.chamfer


def test_max_dist_counts_agree_between_paths():
    _pymeshlab_or_skip()
    v, f = _sphere(4)
    small = v * 0.2 + np.array([1.0, 0.0, 0.0])
    k = paper_metrics(v, f, small, f, num_samples=50_000, method="kdtree")
    p = paper_metrics(v, f, small, f, num_samples=50_000, method="pymeshlab")
    assert p.num_samples_gt == pytest.approx(k.num_samples_gt, rel=0.08)  # ~3.5 sigma of 3.8k kept
    assert p.chamfer == pytest.approx(k.chamfer, rel=RTOL_PATHS)


def test_cos_sim_takes_absolute_value_of_means():
    v, f = _sphere(4)
    m = paper_metrics(v, f, v * 1.01, f[:, ::-1], num_samples=20_000)  # inward normals
    assert m.cos_gt_to_pred < -0.99 and m.cos_pred_to_gt < -0.99
    assert m.cos_sim > 0.99


def test_paper_metrics_is_seeded():
    a, b = _bumpy(3, 0.1, 0), _bumpy(3, 0.1, 1)
    m1 = paper_metrics(*a, *b, num_samples=5000, rng=7)
    m2 = paper_metrics(*a, *b, num_samples=5000, rng=np.random.default_rng(7))
    assert m1 == m2


def test_paper_metrics_rejects_bad_input():
    v, f = _sphere(2)
    with pytest.raises(ShapeError, match="gt_v"):
        paper_metrics(v[:, :2], f, v, f, num_samples=100)
    with pytest.raises(ShapeError, match="pred_f"):
        paper_metrics(v, f, v, f.astype(np.float64), num_samples=100)
    bad = v.copy()
    bad[0, 0] = np.nan
    with pytest.raises(NonFiniteError, match="pred_v"):
        paper_metrics(v, f, bad, f, num_samples=100)
    with pytest.raises(MeshError, match="gt_f"):
        paper_metrics(v, f + len(v), v, f, num_samples=100)
    with pytest.raises(ConfigError, match="method"):
        paper_metrics(v, f, v, f, num_samples=100, method="open3d")


def test_paper_metrics_points_meshes_both_clouds(monkeypatch):
    calls = []
    sphere = _sphere(3)

    def fake_poisson_mesh(points, normals, settings=None):
        calls.append((points.shape, normals.shape, settings))
        return sphere[0] * (1.0 + 0.01 * len(calls)), sphere[1]

    fake = types.ModuleType("fite.geometry.poisson")
    fake.closed_poisson_mesh = fake_poisson_mesh  # the retrying entry point paper_metrics_points uses
    fake.PoissonSettings = lambda: "default"
    monkeypatch.setitem(sys.modules, "fite.geometry.poisson", fake)
    pts = np.random.default_rng(0).normal(size=(50, 3))
    m = paper_metrics_points(pts, pts, pts[:40], pts[:40], num_samples=2000, poisson="S")
    assert calls == [((50, 3), (50, 3), "S"), ((40, 3), (40, 3), "S")]
    assert m.diag_gt == pytest.approx(1.01 * _diag(sphere[0]))
    with pytest.raises(ShapeError, match="pred_normals"):
        paper_metrics_points(pts, pts, pts[:40], pts[:39], num_samples=2000)


@pytest.mark.slow
def test_paper_metrics_points_with_real_poisson():
    poisson = pytest.importorskip("fite.geometry.poisson")
    n = sample_surface(*_sphere(4), 5000, rng=0).points
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    coarse = poisson.PoissonSettings(depth=6, num_threads=1)  # depth 9 takes minutes here
    m = paper_metrics_points(n, n, n * 1.01, n, poisson=coarse, num_samples=20_000)
    assert m.chamfer < 1e-4 and m.cos_sim > 0.99


# --------------------------------------------------------------------------------------- points


def _brute_point_metrics(pred_p, pred_n, gt_p, gt_n):
    d2 = ((pred_p[:, None] - gt_p[None]) ** 2).sum(-1)  # (M, N): fine for 300 points
    i_pred = d2.argmin(1)
    plane = ((gt_p[i_pred] - pred_p) * gt_n[i_pred]).sum(1)
    return {
        "s2m": d2.min(0).mean(),
        "m2s": d2.min(1).mean(),
        "m2s_plane": (plane**2).mean(),
        "normal_l1": np.abs(pred_n - gt_n[i_pred]).mean(),
    }


def _cloud(rng, n):
    p = rng.normal(size=(n, 3)) * 0.3
    nrm = rng.normal(size=(n, 3))
    return p, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def test_point_metrics_match_brute_force(rng):
    pred_p, pred_n = _cloud(rng, 300)
    gt_p, gt_n = _cloud(rng, 250)
    m = point_metrics(pred_p, pred_n, gt_p, gt_n)
    assert isinstance(m, PointMetrics) and (m.num_pred, m.num_gt) == (300, 250)
    for name, ref in _brute_point_metrics(pred_p, pred_n, gt_p, gt_n).items():
        assert getattr(m, name) == pytest.approx(ref, rel=RTOL_BRUTE), name
    assert m.chamfer_x1e4 == pytest.approx((m.s2m + m.m2s) * 1e4)
    assert (m.s2m_x1e4, m.m2s_x1e4) == pytest.approx((m.s2m * 1e4, m.m2s * 1e4))


def test_point_metrics_accept_tensors(rng):
    pred_p, pred_n = _cloud(rng, 100)
    gt_p, gt_n = _cloud(rng, 80)
    ref = point_metrics(pred_p, pred_n, gt_p, gt_n)
    t = [torch.tensor(x, dtype=torch.float32, requires_grad=True) for x in (pred_p, pred_n)]
    m = point_metrics(*t, torch.tensor(gt_p), torch.tensor(gt_n))
    assert m.s2m == pytest.approx(ref.s2m, rel=1e-5)  # float32 inputs


def test_point_metrics_reject_bad_input(rng):
    p, n = _cloud(rng, 20)
    with pytest.raises(ShapeError, match="pred_normals"):
        point_metrics(p, n[:19], p, n)
    with pytest.raises(ShapeError, match="gt_points"):
        point_metrics(p, n, p[:, :2], n)
    with pytest.raises(ShapeError, match="gt_points"):
        point_metrics(p, n, p[:0], n[:0])
    bad = p.copy()
    bad[3, 1] = np.inf
    with pytest.raises(NonFiniteError, match="pred_points"):
        point_metrics(bad, n, p, n)


def test_fast_chamfer_matches_brute_force(rng):
    pred, _ = _cloud(rng, 300)
    gt, _ = _cloud(rng, 200)
    d2 = ((pred[:, None] - gt[None]) ** 2).sum(-1)
    raw_gt, raw_pred = d2.min(0).mean(), d2.min(1).mean()
    assert fast_chamfer(pred, gt, normalise_by="none") == pytest.approx(
        0.5 * (raw_gt + raw_pred), rel=RTOL_BRUTE
    )
    dg, dp = _diag(gt), _diag(pred)
    assert fast_chamfer(pred, gt) == pytest.approx(
        0.5 * (raw_gt + raw_pred) / dg**2, rel=RTOL_BRUTE
    )
    assert fast_chamfer(pred, gt, normalise_by="each_bbox") == pytest.approx(
        0.5 * (raw_gt / dg**2 + raw_pred / dp**2), rel=RTOL_BRUTE
    )
    with pytest.raises(ConfigError, match="normalise_by"):
        fast_chamfer(pred, gt, normalise_by="pred_bbox")


def test_fast_chamfer_approximates_paper_chamfer():
    v, f = _sphere(5)
    gt = sample_surface(v, f, 50_000, rng=0).points
    pred = sample_surface(v * 1.01, f, 50_000, rng=1).points
    paper = paper_metrics(v, f, v * 1.01, f, num_samples=50_000).chamfer
    fast = fast_chamfer(pred, gt, normalise_by="each_bbox")
    assert paper < fast < 2 * paper  # biased upwards by the point spacing


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 60), m=st.integers(2, 60))
def test_chamfer_ignores_point_order(seed, n, m):
    rng = np.random.default_rng(seed)
    pred_p, pred_n = _cloud(rng, m)
    gt_p, gt_n = _cloud(rng, n)
    pp, pg = rng.permutation(m), rng.permutation(n)
    a = fast_chamfer(pred_p, gt_p, normalise_by="each_bbox")
    b = fast_chamfer(pred_p[pp], gt_p[pg], normalise_by="each_bbox")
    assert a == pytest.approx(b, rel=1e-12, abs=1e-300)
    ma, mb = (
        point_metrics(pred_p, pred_n, gt_p, gt_n),
        point_metrics(pred_p[pp], pred_n[pp], gt_p[pg], gt_n[pg]),
    )
    assert (mb.s2m, mb.m2s) == pytest.approx((ma.s2m, ma.m2s), rel=1e-12, abs=1e-300)


def test_nearest_falls_back_to_scipy(monkeypatch, rng):
    q, r = rng.normal(size=(500, 3)), rng.normal(size=(400, 3))
    d_fast, i_fast = nearest(q, r)
    monkeypatch.setitem(sys.modules, "pykdtree.kdtree", None)  # makes the import fail
    d_slow, i_slow = nearest(q, r)
    assert d_slow.dtype == np.float64 and i_slow.dtype == np.int64 and i_slow.shape == (500,)
    np.testing.assert_allclose(d_slow, d_fast, rtol=1e-12)
    np.testing.assert_array_equal(i_slow, i_fast)
