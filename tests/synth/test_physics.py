"""Simulated garments (fite.synth.physics): the helpers against analytic cases, and the solver (when
newton is installed) against free fall, contact, pinning and bitwise determinism on a tiny body."""

from __future__ import annotations

import dataclasses
import sys

import igl
import numpy as np
import pytest
import trimesh

from fite.errors import ConfigError
from fite.synth.garments import Garment, Outfit
from fite.synth.physics import (
    PhysicsSettings,
    _schedule,
    collider_vertices,
    decimate_collider,
    edge_stretch,
    project_outside,
    push_outside,
    require_engine,
)
from fite.testing import tiny_body


def _sphere_and_points(seed: int, n: int, r_min: float):
    """A 10 cm icosphere (vertices, faces) and n points at random directions d and radii r in [r_min, 0.13)."""
    s = trimesh.creation.icosphere(subdivisions=5, radius=0.1)
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(r_min, 0.13, n)
    return np.asarray(s.vertices), np.asarray(s.faces, np.int64), d, r, d * r[:, None], rng


def test_push_outside_sphere():
    v, f, d, r, x, _ = _sphere_and_points(0, 200, 0.02)
    y = push_outside(x, v, f, 0.004)
    moved = r < 0.1 + 0.004 - 1e-3  # inside, or outside but closer than the clearance (sphere ~exact)
    ry = np.linalg.norm(y, axis=1)
    assert np.all(np.abs(ry[moved] - 0.104) < 1e-3)  # on the polyhedron + 4 mm, along the radius
    assert np.allclose(y[moved] / ry[moved, None], d[moved], atol=2e-2)
    assert np.array_equal(y[r > 0.106], x[r > 0.106])  # far enough: untouched


def test_project_outside_sphere_and_velocity():
    v, f, d, r, x, rng = _sphere_and_points(3, 300, 0.07)
    vel = rng.normal(size=(300, 3))
    body_vel = np.tile([0.0, 0.5, 0.0], (len(v), 1))  # the sphere moves up at 0.5 m/s
    y, w, moved, sd, _ = project_outside(x, vel, v, body_vel, f, np.zeros(len(f), bool), 0.002)
    assert np.array_equal(moved, sd < 0.002) and moved.any() and (~moved).any()
    assert np.all(np.abs(sd - (r - 0.1)) < 3e-4)  # the polyhedron is within 0.2 mm of the sphere
    ry = np.linalg.norm(y, axis=1)
    assert np.all(np.abs(ry[moved] - 0.102) < 3e-4) and np.allclose(y[moved] / ry[moved, None], d[moved], atol=1e-2)
    assert np.array_equal(y[~moved], x[~moved]) and np.array_equal(w[~moved], vel[~moved])
    n = y[moved] / ry[moved, None]
    rel_n = ((w[moved] - [0.0, 0.5, 0.0]) * n).sum(1)
    before = ((vel[moved] - [0.0, 0.5, 0.0]) * n).sum(1)
    assert np.all(rel_n > -5e-2)  # no velocity into the body relative to it (facet vs radial normal: ~1°)
    assert np.allclose(rel_n[before > 0.05], before[before > 0.05], atol=5e-2)  # separating: untouched
    tangential = w[moved] - (w[moved] * n).sum(1, keepdims=True) * n
    assert np.allclose(tangential, vel[moved] - (vel[moved] * n).sum(1, keepdims=True) * n, atol=5e-2)


def test_project_outside_sticky_goes_back_with_the_surface():
    s = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    v, f = np.asarray(s.vertices), np.asarray(s.faces, np.int64)
    body_vel = np.tile([0.0, 0.5, 0.0], (len(v), 1))
    rim = np.zeros(len(f), bool)
    before = np.array([[0.0, 0.105, 0.0], [0.105, 0.0, 0.0], [0.0, 0.0, 0.2]])
    _, _, _, _, face = project_outside(before, np.zeros_like(before), v, body_vel, f, rim, 0.002)
    now = np.array([[0.0, 0.095, 0.0], [0.1005, 0.0, 0.0], [0.0, 0.0, 0.19]])  # inside, 0.5 mm out, far
    vel = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    y, w, moved, sd, _ = project_outside(now, vel, v, body_vel, f, rim, 0.002, previous=before,
                                         previous_face=face, dt=0.01)
    assert moved.tolist() == [True, True, False]
    assert np.allclose(y[0], before[0] + [0.0, 0.005, 0.0]) and np.allclose(w[0], [0.0, 0.5, 0.0])  # carried back
    assert abs(np.linalg.norm(y[1]) - 0.102) < 3e-4  # outside but too close: pushed out as before
    assert np.array_equal(y[2], now[2]) and np.array_equal(w[2], vel[2])


def test_project_outside_skips_rim_faces():
    s = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    v, f = np.asarray(s.vertices), np.asarray(s.faces, np.int64)
    x = np.array([[0.0, 0.0, -0.095], [0.0, 0.0, 0.095]])  # inside, near the bottom and near the top
    rim = v[f].mean(1)[:, 2] < 0  # the lower half counts as the open rim of a body part
    y, _, moved, _, _ = project_outside(x, np.zeros_like(x), v, np.zeros_like(v), f, rim, 0.002)
    assert moved.tolist() == [False, True] and np.array_equal(y[0], x[0]) and y[1, 2] > 0.1


def test_decimate_collider_keeps_surface_and_weights():
    s = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    v, f = np.asarray(s.vertices), np.asarray(s.faces, np.int64)
    w = np.stack([1.0 + v[:, 0], 1.0 - v[:, 0], 0.5 + v[:, 2]], 1)  # linear in position
    u, g, wu = decimate_collider(v, f, w, 0.25)
    assert abs(len(g) - 0.25 * len(f)) <= 2 and g.max() == len(u) - 1 and len(np.unique(g)) == len(u)
    r = np.linalg.norm(u, axis=1)
    assert np.all(np.abs(r - 0.1) < 4e-3)  # on the sphere, within the coarse mesh's chord error
    expect = np.stack([1.0 + u[:, 0], 1.0 - u[:, 0], 0.5 + u[:, 2]], 1)
    assert np.allclose(wu, expect, atol=5e-4)  # interpolated at the closest surface point
    assert decimate_collider(v, f, w, 1.0)[1] is f


def test_collider_vertices_brute_force():
    rng = np.random.default_rng(1)
    body = rng.uniform(-1, 1, (500, 3))
    free = rng.uniform(-0.3, 0.3, (40, 3))
    got = collider_vertices(body, free, 0.25)
    d = np.linalg.norm(body[:, None] - free[None], axis=2).min(1)
    assert np.array_equal(got, np.flatnonzero(d <= 0.25))
    assert collider_vertices(body, np.zeros((0, 3)), 0.25).size == 0


def test_edge_stretch_analytic():
    rest = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0]])
    edges = np.array([[0, 1], [0, 2]])
    v = np.stack([rest * 1.1, rest * [1, 0.5, 1]])
    got = edge_stretch(v, rest, edges)
    assert np.allclose(got, [[0.1, 0.1], [0.0, -0.5]])


def test_schedule_blends_from_rest():
    rng = np.random.default_rng(2)
    poses = rng.normal(size=(5, 4, 3)) * 0.3
    transl = rng.normal(size=(5, 3))
    s = PhysicsSettings(preroll_s=0.2, settle_s=0.1)
    P, T, start = _schedule(poses, transl, 3, 30.0, s)
    assert start == 6 + 3 and len(P) == start + 4
    assert np.allclose(P[:6, 0], poses[0, 0]) and np.allclose(T[:start], transl[0])  # root placed at once
    assert np.allclose(P[0, 1:], 0) and np.allclose(P[3, 1:], 0.5 * poses[0, 1:])  # slerp from rest
    assert np.allclose(P[6:start], poses[0]) and np.allclose(P[start:], poses[:4])


@pytest.mark.parametrize("field,value", [("substeps", 0), ("fabric", "wool"), ("margin_m", 0.0), ("body_projection", "on"),
                                         ("settle_s", -1.0)])
def test_settings_validate(field, value):
    with pytest.raises(ConfigError, match=field.split("_")[0]):
        dataclasses.replace(PhysicsSettings(), **{field: value}).validate()


def test_missing_engine_is_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "newton", None)  # import newton raises ImportError
    with pytest.raises(ConfigError, match=r"pip install fite\[physics\]"):
        require_engine()


# ----------------------------------------------------------------------------------------- solver
@pytest.fixture(scope="module")
def engine():
    pytest.importorskip("newton", reason="the cloth engine is optional: pip install fite[physics]")


@pytest.mark.slow
def test_free_fall_matches_implicit_euler(engine):
    from fite.synth.physics import simulate_sequence

    body = tiny_body()
    patch = trimesh.creation.box(extents=(0.2, 0.01, 0.2))  # far above the body: no collider
    v = np.asarray(patch.vertices) + [0, 3.0, 0]
    w = np.zeros((len(v), body.num_joints))
    w[:, 0] = 1
    g = Garment("patch", v, np.asarray(patch.faces, np.int64), w, np.ones(len(v)), np.zeros(len(v))).validate()
    outfit = Outfit("patch", (g,), np.zeros(0, np.int64))
    pose = np.zeros((4, body.num_joints, 3))
    # 10 substeps: the fall stays under VBD's per-step displacement bound (~0.85 × (margin + gap) / 2)
    s = PhysicsSettings(substeps=10, iterations=10, preroll_s=0.0, settle_s=0.0)
    res = simulate_sequence(outfit, body, pose, np.zeros((4, 3)), [0, 1, 2], s)
    assert res.stats["collider_vertices"] == 0
    dt = 1 / (30 * 10)
    for j, k in enumerate([0, 1, 2]):
        n = 10 * k
        expected = -9.81 * dt * dt * n * (n + 1) / 2  # backward Euler: v += g dt, x += v dt
        assert np.allclose(res.garments[0][j] - v, [0, expected, 0], atol=1e-5), (k, expected)


@pytest.mark.slow
def test_skirt_on_walking_anny(engine, anny_build):
    from fite.motion.procedural import procedural_motion
    from fite.synth import embedded_outfit
    from fite.synth.deform import DeformOptions, frame_context, skin_points
    from fite.synth.physics import simulate_sequence

    body = anny_build.body
    outfit = embedded_outfit("skirt", anny_build)
    walk = procedural_motion("walk", body, seconds=0.5, fps=30)
    pose, transl = walk.poses.numpy(), walk.transl.numpy()
    s = PhysicsSettings(preroll_s=0.3, settle_s=0.1)
    frames = [0, 7, 14]
    a = simulate_sequence(outfit, body, pose, transl, frames, s)
    b = simulate_sequence(outfit, body, pose, transl, frames[:2], s)  # causal: the same first frames
    assert a.garments[0] is None  # the tights torso has no free cloth: left to the procedural deformation
    assert np.array_equal(a.garments[1][:2], b.garments[1])  # bitwise deterministic
    assert a.stats["nan_frames"] == 0 and np.isfinite(a.garments[1]).all()
    assert a.stats["edge_stretch_p99"] < 0.10, a.stats
    g = outfit.garments[1]
    pinned = g.hang == 0
    bf = body.faces.numpy().astype(np.int64)
    sign = igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER
    rest_drop = g.vertices[~pinned, 1].mean() - g.vertices[pinned, 1].mean()
    for j, f in enumerate(frames):
        ctx = frame_context(body, pose[f], transl[f], DeformOptions())
        x = a.garments[1][j]
        lbs = skin_points(g.vertices, g.weights, ctx.A)[pinned]
        target = push_outside(lbs, ctx.body_v, bf, DeformOptions().clearance_m)
        assert np.abs(x[pinned] - target).max() < 1e-4  # the waist follows the binding, kept outside
        sd = igl.signed_distance(x, ctx.body_v, bf, sign)[0]
        assert (sd >= -1e-3).mean() >= 0.998 and sd.min() > -s.margin_m, (f, sd.min())  # measured: 99.90%, −4.7 mm
        drop = x[~pinned, 1].mean() - x[pinned, 1].mean()
        assert abs(drop - rest_drop) < 0.03  # the cloth hangs below the waist as at rest, ± 3 cm


@pytest.mark.slow
def test_synth_with_physics_end_to_end(tmp_path, engine, monkeypatch):
    import json

    from fite.data.check import check_subject
    from fite.geometry.poisson import PoissonSettings
    from fite.synth import generate_subject
    from fite.synth import physics as physics_module
    from fite.synth.scanner import ScannerSettings

    scanner = ScannerSettings(num_views=12, pixel_m=0.009, num_points=1000,
                              poisson=PoissonSettings(depth=6, num_threads=1))
    s = PhysicsSettings(substeps=3, iterations=3, preroll_s=0.1, settle_s=0.1)
    kw = dict(outfit_spec="skirt", motion="walk", seconds=0.4, fps=10, frames=3, scanner=scanner, workers=1,
              preview=False, physics=s)
    rep = generate_subject(tmp_path / "s", **kw)
    assert rep.written["train"] == 2 and rep.written["test"] == 1 and not rep.failed
    info = json.loads((tmp_path / "s" / "subject.json").read_text())
    rec = info["settings"]["physics"]
    assert rec["engine"] == "newton" and rec["newton"] and rec["substeps"] == 3 and rec["fabric"] == "cotton"
    assert set(info["physics_stats"]) == {"motion", "canonical"}
    assert info["physics_stats"]["motion"]["nan_frames"] == 0
    cache = np.load(tmp_path / "s" / "fite" / "physics" / "motion.npz")
    assert list(cache["frames"]) == [0, 1, 2, 3] and "garment0_v" not in cache  # the tights torso: procedural
    assert check_subject(tmp_path / "s").ok
    # a lost frame is scanned again from the cached simulation, without simulating
    next((tmp_path / "s" / "test").glob("*.npz")).unlink()

    def no_simulation(*a, **k):
        raise AssertionError("simulated again")

    monkeypatch.setattr(physics_module, "simulate_sequence", no_simulation)
    again = generate_subject(tmp_path / "s", **kw)
    assert again.written["test"] == 1 and again.skipped == 2
