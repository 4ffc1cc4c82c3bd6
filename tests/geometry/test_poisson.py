"""Screened Poisson meshes: closed, one component, outward, and close to the sampled surface."""

from __future__ import annotations

import igl
import numpy as np
import pytest
import trimesh

from fite.errors import MeshError, NonFiniteError, ShapeError
from fite.geometry import poisson as poisson_module
from fite.geometry.poisson import PoissonSettings, poisson_mesh
from fite.geometry.sampling import sample_surface
from fite.testing import random_pose

HAND_JOINTS = ("left_wrist", "right_wrist", "left_hand", "right_hand")


def _sphere_points(n, r, rng, center=(0.0, 0.0, 0.0)):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return r * d + np.asarray(center), d


def _assert_closed_single(v, f):
    assert v.dtype == np.float64 and f.dtype == np.int64
    assert v.shape[1] == 3 and f.shape[1] == 3 and len(f) > 0
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(f))
    assert labels.max() == 0, f"{labels.max() + 1} components"
    assert mesh.volume > 0
    return mesh


def test_sphere_radius_and_closedness(rng):
    r = 0.5
    p, n = _sphere_points(10000, r, rng)
    v, f = poisson_mesh(p, n, PoissonSettings(depth=7))
    mesh = _assert_closed_single(v, f)
    radius = np.linalg.norm(v, axis=1)
    # depth 7 cells are 1.1 m / 128 ≈ 9 mm; screened Poisson is far more accurate than a cell.
    assert np.abs(radius - r).max() < 2e-3, np.abs(radius - r).max()
    assert abs(mesh.volume / (4 / 3 * np.pi * r**3) - 1) < 0.01


def test_inward_normals_still_give_outward_faces(rng):
    p, n = _sphere_points(5000, 0.3, rng)
    v, f = poisson_mesh(p, -n, PoissonSettings(depth=5))
    _assert_closed_single(v, f)


def test_keeps_largest_component(rng):
    pa, na = _sphere_points(8000, 0.3, rng, center=(-1.0, 0, 0))
    pb, nb = _sphere_points(2000, 0.1, rng, center=(1.0, 0, 0))
    p, n = np.concatenate([pa, pb]), np.concatenate([na, nb])
    v, f = poisson_mesh(p, n, PoissonSettings(depth=6))
    _assert_closed_single(v, f)
    assert np.abs(v[:, 0] + 1.0).max() < 0.31  # only the big sphere around x = -1 is left
    v2, f2 = poisson_mesh(p, n, PoissonSettings(depth=6, keep_largest_component=False))
    assert len(f2) > len(f)


def test_input_and_result_errors(rng, monkeypatch):
    p, n = _sphere_points(200, 0.3, rng)
    with pytest.raises(ShapeError, match="normals"):
        poisson_mesh(p, n[:-1])
    with pytest.raises(ShapeError, match="points"):
        poisson_mesh(p[:, :2], n)
    bad = p.copy()
    bad[0, 0] = np.nan
    with pytest.raises(NonFiniteError, match="points"):
        poisson_mesh(bad, n)
    with pytest.raises(MeshError, match="has 5 points; expected at least"):
        poisson_mesh(p[:5], n[:5])
    with pytest.raises(ValueError, match="depth"):
        poisson_mesh(p, n, PoissonSettings(depth=0))
    monkeypatch.setattr(
        poisson_module, "_run_pymeshlab", lambda *a: (np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    )
    with pytest.raises(MeshError, match="produced no faces"):
        poisson_mesh(p, n)


def test_open_result_is_refused():
    m = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)
    with pytest.raises(MeshError, match="not watertight: 3 of"):
        poisson_module._check_closed(v, f[1:], depth=9)


def two_sided_distances(v_ref, f_ref, v, f, *, num_samples=200_000):
    """Distances (metres) of samples on (v, f) to the reference surface and of reference samples
    to (v, f), with the reference face each distance belongs to."""
    f_ref = np.ascontiguousarray(f_ref, dtype=np.int64)
    s = sample_surface(v, f, num_samples, rng=1)
    d1, face1, _ = igl.point_mesh_squared_distance(s.points, v_ref, f_ref)
    g = sample_surface(v_ref, f_ref, num_samples, rng=2)
    d2, _, _ = igl.point_mesh_squared_distance(g.points, v, f)
    return np.sqrt(np.concatenate([d1, d2])), np.concatenate([face1, g.face_idx])


@pytest.mark.slow
def test_posed_anny_body_depth9(anny_body):
    body = anny_body
    pose = random_pose(body.num_joints, scale=0.4)  # moderate: 0.1 % of surface self-overlaps
    v_b = body.posed_vertices(pose.to(body.vertices.dtype)).numpy().astype(np.float64)
    f_b = body.faces.numpy().astype(np.int64)
    s = sample_surface(v_b, f_b, 50_000, rng=0)
    v, f = poisson_mesh(s.points, s.normals, PoissonSettings(depth=9))
    _assert_closed_single(v, f)
    d, face = two_sided_distances(v_b, f_b, v, f)
    dominant = body.weights.numpy().argmax(1)
    hand_vertex = np.isin(dominant, [body.joint_index(j) for j in HAND_JOINTS])
    hand = hand_vertex[f_b[face]].any(1)
    body_mean, body_p99 = d[~hand].mean(), np.percentile(d[~hand], 99)
    hand_mean, hand_p99 = d[hand].mean(), np.percentile(d[hand], 99)
    print(
        f"body mean {body_mean * 1e3:.2f} mm p99 {body_p99 * 1e3:.2f} mm; "
        f"hands mean {hand_mean * 1e3:.2f} mm p99 {hand_p99 * 1e3:.2f} mm"
    )
    assert d.mean() <= 1.5e-3 and np.percentile(d, 99) <= 5e-3
    assert body_mean <= 1.5e-3 and body_p99 <= 5e-3
    assert hand_mean <= 3e-3 and hand_p99 <= 10e-3  # fingers are thinner than a depth-9 cell


def test_touching_surfaces_stay_closed():
    """Two spheres touching at a point and a thin gap: marching cubes may join them along edges or
    vertices; the repair keeps the largest component watertight."""
    import trimesh

    from fite.geometry.poisson import PoissonSettings, poisson_mesh
    from fite.geometry.sampling import sample_surface

    a = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    b = trimesh.creation.icosphere(subdivisions=4, radius=0.3).apply_translation([0.601, 0, 0])
    m = trimesh.util.concatenate([a, b])
    s = sample_surface(m.vertices, m.faces, 20000, rng=0)
    v, f = poisson_mesh(s.points, s.normals, PoissonSettings(depth=7))
    out = trimesh.Trimesh(v, f, process=False)
    assert out.is_watertight and out.volume > 0
