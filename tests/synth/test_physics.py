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
    edge_stretch,
    push_outside,
    require_engine,
)
from fite.testing import tiny_body


def test_push_outside_sphere():
    s = trimesh.creation.icosphere(subdivisions=5, radius=0.1)
    v, f = np.asarray(s.vertices), np.asarray(s.faces, np.int64)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(0.02, 0.13, 200)
    x = d * r[:, None]
    y = push_outside(x, v, f, 0.004)
    moved = r < 0.1 + 0.004 - 1e-3  # inside, or outside but closer than the clearance (sphere ~exact)
    ry = np.linalg.norm(y, axis=1)
    assert np.all(np.abs(ry[moved] - 0.104) < 1e-3)  # on the polyhedron + 4 mm, along the radius
    assert np.allclose(y[moved] / ry[moved, None], d[moved], atol=2e-2)
    assert np.array_equal(y[r > 0.106], x[r > 0.106])  # far enough: untouched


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


@pytest.mark.parametrize("field,value", [("substeps", 0), ("fabric", "wool"), ("margin_m", 0.0),
                                         ("settle_s", -1.0)])
def test_settings_validate(field, value):
    with pytest.raises(ConfigError, match=field.split("_")[0]):
        dataclasses.replace(PhysicsSettings(), **{field: value}).validate()


def test_missing_engine_is_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "newton", None)  # import newton raises ImportError
    with pytest.raises(ConfigError, match=r"pip install fite\[physics\]"):
        require_engine()


# ----------------------------------------------------------------------------------------- solver
def _standing_body():
    """A standing lower body: a pelvis cylinder and two leg cylinders along +Y (one closed surface
    each, touching at the hips), weighted to the SMPL-like pelvis, hips, spine and knees."""
    import json

    import torch

    from fite.body.skinned_body import SkinnedBody
    from fite.testing import SMPL_JOINT_NAMES, SMPL_LIKE_JOINTS, _soft_bone_weights

    up = trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0])  # trimesh's cylinders run along Z
    parts = [trimesh.creation.cylinder(radius=0.13, height=0.35, sections=24,
                                       transform=trimesh.transformations.translation_matrix((0, 1.05, 0)) @ up)]
    for x in (0.1, -0.1):
        parts.append(trimesh.creation.cylinder(radius=0.06, height=0.85, sections=16,
                                               transform=trimesh.transformations.translation_matrix((x, 0.45, 0)) @ up))
    mesh = trimesh.util.concatenate(parts).subdivide()
    v = np.asarray(mesh.vertices)
    joints, parents = SMPL_LIKE_JOINTS[:6], [-1, 0, 0, 0, 1, 2]
    return SkinnedBody(vertices=torch.from_numpy(v), faces=torch.from_numpy(np.asarray(mesh.faces, np.int64)),
                       weights=torch.from_numpy(_soft_bone_weights(v, joints, parents, sigma=0.08)),
                       joints=torch.from_numpy(joints.copy()), parents=torch.tensor(parents),
                       joint_names=tuple(SMPL_JOINT_NAMES[:6]), tpose=torch.zeros(6, 3, dtype=torch.float64),
                       source=json.dumps({"model": "standing"})).validate()


def _tube_skirt(body) -> Outfit:
    """A flared tube around the pelvis: the top three rings pinned (hang 0), the rest free."""
    rings, around = 20, 40  # ~2.5 cm edges, as the embedded garments
    y = np.linspace(1.10, 0.62, rings)
    radius = np.linspace(0.15, 0.20, rings)
    a = np.linspace(0, 2 * np.pi, around, endpoint=False)
    v = np.stack([np.outer(radius, np.cos(a)), np.repeat(y[:, None], around, 1), np.outer(radius, np.sin(a))], -1)
    v = v.reshape(-1, 3)
    f = []
    for i in range(rings - 1):
        for j in range(around):
            p, q = i * around + j, i * around + (j + 1) % around
            f += [[p, p + around, q], [q, p + around, q + around]]
    hang = np.clip((1.10 - v[:, 1]) / 0.48, 0, 1)
    hang[:3 * around] = 0.0
    w = np.zeros((len(v), body.num_joints))
    w[:, 0] = 1.0  # the pelvis
    g = Garment("tube", v, np.asarray(f, np.int64), w, hang, np.zeros(len(v))).validate()
    return Outfit("tube", (g,), np.zeros(0, np.int64))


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
def test_skirt_on_moving_body(engine):
    from fite.synth.deform import DeformOptions, frame_context, skin_points
    from fite.synth.physics import simulate_sequence

    body = _standing_body()
    outfit = _tube_skirt(body)
    J = body.num_joints
    t = np.linspace(0, 1, 16)
    pose = np.zeros((16, J, 3))
    pose[:, 1, 0] = 0.35 * np.sin(np.pi * t)  # the left thigh swings forward and back, ~0.5 m/s at the hem
    pose[:, 2, 0] = -0.35 * np.sin(np.pi * t)
    transl = np.zeros((16, 3))
    transl[:, 2] = 0.3 * t  # walking forward
    s = PhysicsSettings(substeps=10, iterations=10, preroll_s=0.2, settle_s=0.2)
    frames = [0, 5, 10, 15]
    a = simulate_sequence(outfit, body, pose, transl, frames, s)
    b = simulate_sequence(outfit, body, pose, transl, frames, s)
    assert np.array_equal(a.garments[0], b.garments[0])  # bitwise deterministic
    assert a.stats["nan_frames"] == 0 and np.isfinite(a.garments[0]).all()
    assert a.stats["edge_stretch_p99"] < 0.10, a.stats
    g = outfit.garments[0]
    pinned = g.hang == 0
    bf = body.faces.numpy().astype(np.int64)
    sign = igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER
    rest_hem = g.vertices[~pinned, 1]
    for j, f in enumerate(frames):
        ctx = frame_context(body, pose[f], transl[f], DeformOptions())
        x = a.garments[0][j]
        lbs = skin_points(g.vertices, g.weights, ctx.A)[pinned]
        target = push_outside(lbs, ctx.body_v, bf, DeformOptions().clearance_m)
        assert np.abs(x[pinned] - target).max() < 1e-5  # pinned rings follow the binding, kept outside
        sd = igl.signed_distance(x, ctx.body_v, bf, sign)[0]
        assert sd[pinned].min() > DeformOptions().clearance_m - 1e-4
        assert (sd >= -1e-3).mean() >= 0.999 and sd.min() > -s.margin_m, (f, sd.min())
        assert np.median(x[~pinned, 1] - transl[f, 1]) < np.median(rest_hem) + 0.02  # hangs, no upward drift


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
