"""Winding-number occupancy: libigl's fast path against a brute-force solid-angle sum and analytic cases."""

from __future__ import annotations

import pickle

import igl
import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from fite.errors import MeshError, NonFiniteError, ShapeError
from fite.geometry.occupancy import (
    OccupancyQuery,
    inside_mask,
    winding_number,
    winding_number_reference,
)

FAR_M = 1e-3  # compare only points farther than 1 mm from the surface (brief; the BVH is approximate near it)
ATOL_FAST = 0.02  # Barnes-Hut at accuracy 2: measured max error 0.006 on a 107k-face body
ATOL_EXACT = 1e-9  # float64 solid-angle sums over a few thousand faces


def _distance(v, f, q) -> np.ndarray:
    sqr_d, _, _ = igl.point_mesh_squared_distance(
        np.ascontiguousarray(q, dtype=np.float64),
        np.ascontiguousarray(v, dtype=np.float64),
        np.ascontiguousarray(f, dtype=np.int64),
    )
    return np.sqrt(sqr_d)


def _queries(v, n, rng, pad=0.1) -> np.ndarray:
    """Half uniform in the padded bounding box, half near the surface (as stage 1 samples)."""
    lo, hi = v.min(0) - pad, v.max(0) + pad
    near = v[rng.integers(0, len(v), n // 2)] + rng.normal(0, 0.025, (n // 2, 3))
    return np.concatenate([rng.uniform(lo, hi, (n - n // 2, 3)), near])


def _sphere(r=0.5, sub=3, center=(0, 0, 0)):
    m = trimesh.creation.icosphere(subdivisions=sub, radius=r)
    return np.asarray(m.vertices) + np.asarray(center), np.asarray(m.faces, dtype=np.int64)


def _two_spheres():
    va, fa = _sphere(0.4, 3, (-0.2, 0, 0))
    vb, fb = _sphere(0.4, 3, (0.2, 0, 0))
    return np.concatenate([va, vb]), np.concatenate([fa, fb + len(va)])


def _torus():
    m = trimesh.creation.torus(
        major_radius=0.4, minor_radius=0.15, major_sections=48, minor_sections=24
    )
    return np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)


def _bent_tiny(tiny):
    """Tiny body with the left leg swung across the right one (they overlap) and a bent knee."""
    pose = torch.zeros(tiny.num_joints, 3, dtype=torch.float64)
    pose[tiny.joint_index("left_hip"), 2] = -0.5
    pose[tiny.joint_index("left_knee"), 0] = 1.2
    return tiny.posed_vertices(pose).numpy(), tiny.faces.numpy()


MESHES = {
    "sphere": lambda tiny: _sphere(),
    "torus": lambda tiny: _torus(),
    "tiny_body": lambda tiny: (tiny.vertices.numpy(), tiny.faces.numpy()),
    "two_spheres": lambda tiny: _two_spheres(),
    "bent_tiny_body": _bent_tiny,
}


@pytest.mark.parametrize("name", list(MESHES))
def test_fast_matches_reference(name, tiny, rng):
    v, f = MESHES[name](tiny)
    q = _queries(v, 3000, rng)
    q = q[_distance(v, f, q) > FAR_M]
    w_ref = winding_number_reference(v, f, q)
    w = winding_number(v, f, q)
    assert w.shape == (len(q),) and w.dtype == np.float64
    err = np.abs(w - w_ref)
    assert err.max() < ATOL_FAST, f"{name}: max |fast - ref| {err.max():.4f} at {q[err.argmax()]}"
    np.testing.assert_array_equal(inside_mask(v, f, q), w_ref > 0.5)
    # Closed meshes: winding numbers are integers away from the surface.
    assert np.abs(w_ref - np.round(w_ref)).max() < 1e-6


def test_self_intersection_counts_overlap_twice(tiny, rng):
    v, f = _two_spheres()
    q = np.array([[0.0, 0, 0], [-0.45, 0, 0], [0.45, 0, 0], [0.9, 0, 0]])
    np.testing.assert_allclose(winding_number_reference(v, f, q), [2, 1, 1, 0], atol=ATOL_EXACT)
    np.testing.assert_array_equal(inside_mask(v, f, q), [True, True, True, False])
    # The bent body overlaps itself too: some points have winding number 2.
    vb, fb = _bent_tiny(tiny)
    w = winding_number(vb, fb, _queries(vb, 20000, rng))
    assert (np.abs(w - 2) < 0.1).sum() > 10


def test_sphere_occupancy_is_radius_test(rng):
    r = 0.5
    v, f = _sphere(r, sub=4)
    q = rng.uniform(-0.8, 0.8, (20000, 3))
    radius = np.linalg.norm(q, axis=1)
    # The icosphere lies within 1 mm of the true sphere (its flat faces sag by < 0.4 mm at r = 0.5).
    keep = np.abs(radius - r) > FAR_M
    occ = OccupancyQuery(v, f)
    np.testing.assert_array_equal(occ.inside(q[keep]), radius[keep] < r)
    small = q[keep][:300]
    np.testing.assert_array_equal(
        winding_number_reference(v, f, small) > 0.5, np.linalg.norm(small, axis=1) < r
    )


def test_open_mesh_gives_fractional_values():
    v, f = _sphere(0.5, sub=3)
    centroid_z = v[f].mean(1)[:, 2]
    f_open = f[centroid_z < 0.45]  # remove a cap around +Z
    q = np.array([[0.0, 0, 0], [0.0, 0, 0.48], [0.0, 0, 2.0], [0.0, 0, -2.0]])
    w = winding_number_reference(v, f_open, q)
    assert 0.9 < w[0] < 1.0  # inside, minus the missing cap's solid angle
    assert 0.3 < w[1] < 0.7  # in the hole: about one half
    assert abs(w[3]) < 0.01 and abs(w[2]) < 0.2  # far away it tends to 0, least on the hole's side
    np.testing.assert_allclose(winding_number(v, f_open, q), w, atol=ATOL_FAST)


def test_threads_chunks_and_pickle_agree(rng):
    v, f = _torus()
    q = _queries(v, 50000, rng)
    one = OccupancyQuery(v, f, num_threads=1).winding_number(q)
    two = OccupancyQuery(v, f, num_threads=2, chunk_size=7000).winding_number(q)
    np.testing.assert_array_equal(one, two)
    occ = pickle.loads(pickle.dumps(OccupancyQuery(v, f)))
    np.testing.assert_array_equal(occ.winding_number(q), one)
    assert occ.winding_number(np.zeros((0, 3))).shape == (0,)


def test_reference_chunking_is_exact(rng):
    v, f = _sphere(0.5, sub=2)
    q = rng.uniform(-1, 1, (257, 3))
    a = winding_number_reference(v, f, q)
    b = winding_number_reference(v, f, q, chunk_size=1)  # one query per chunk
    np.testing.assert_allclose(a, b, atol=ATOL_EXACT)


@settings(max_examples=20, deadline=None)
@given(
    t=st.tuples(*[st.floats(-5, 5, allow_subnormal=False)] * 3),
    seed=st.integers(0, 2**16),
)
def test_reference_invariants(t, seed):
    """Translating mesh and queries together changes nothing; flipping the faces negates."""
    v, f = _sphere(0.5, sub=1)
    q = np.random.default_rng(seed).uniform(-1, 1, (50, 3))
    w = winding_number_reference(v, f, q)
    np.testing.assert_allclose(winding_number_reference(v + t, f, q + t), w, atol=1e-7)
    np.testing.assert_allclose(winding_number_reference(v, f[:, ::-1], q), -w, atol=ATOL_EXACT)


def test_input_errors():
    v, f = _sphere(0.5, sub=1)
    q = np.zeros((4, 3))
    with pytest.raises(ShapeError, match="vertices"):
        winding_number(v[:, :2], f, q)
    with pytest.raises(ShapeError, match="faces"):
        winding_number(v, f[:, :2], q)
    with pytest.raises(ShapeError, match="queries"):
        winding_number(v, f, q[:, :2])
    with pytest.raises(MeshError, match=r"indexes vertices 1\.\.42; expected 0\.\.41"):
        winding_number(v, np.where(f == 0, len(v), f), q)
    with pytest.raises(MeshError, match="empty"):
        OccupancyQuery(v, np.zeros((0, 3), dtype=np.int64))
    with pytest.raises(MeshError, match="integer"):
        winding_number(v, f.astype(np.float64), q)
    bad = v.copy()
    bad[3, 1] = np.nan
    with pytest.raises(NonFiniteError, match="vertices"):
        winding_number_reference(bad, f, q)
    with pytest.raises(NonFiniteError, match="queries"):
        OccupancyQuery(v, f).inside(np.full((2, 3), np.inf))
