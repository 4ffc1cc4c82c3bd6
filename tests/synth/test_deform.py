"""Pose-dependent garment deformation: collision, hanging skirts, folds, purity."""

from __future__ import annotations

import math

import igl
import numpy as np
import pytest
import torch

from fite.motion.procedural import procedural_motion
from fite.synth import DeformOptions, embedded_outfit, pose_body_visible, pose_outfit
from fite.synth.deform import bend_angles

PENETRATION_M = -1e-3  # ≥ 99% of garment vertices at signed distance ≥ −1 mm


@pytest.fixture(scope="module")
def poses(anny_build):
    body = anny_build.body
    walk = procedural_motion("walk", body, seconds=1.2, fps=10)
    knee = torch.zeros(body.num_joints, 3, dtype=torch.float64)
    knee[body.joint_index("left_hip")] = torch.tensor([-1.4, 0.0, 0.0])  # thigh forward and up
    knee[body.joint_index("left_knee")] = torch.tensor([1.6, 0.0, 0.0])
    return {"walk": (walk.poses[3], walk.transl[3]), "knee-raise": (knee, torch.zeros(3)),
            "tpose": (body.tpose, torch.zeros(3))}


@pytest.fixture(scope="module")
def skirt(anny_build):
    return embedded_outfit("skirt", anny_build)


def _posed_body(body, pose, transl):
    return body.posed_vertices(pose.double(), transl.double()).numpy(), body.faces.numpy()


@pytest.mark.parametrize("outfit", ["tights", "skirt", "long-dress"])
def test_pose_outfit_penetration(anny_build, poses, outfit):
    o = embedded_outfit(outfit, anny_build)
    body = anny_build.body
    for name, (pose, transl) in poses.items():
        out = pose_outfit(o, body, pose, transl)
        assert len(out) == len(o.garments)
        X = np.concatenate([v for v, _ in out])
        assert np.isfinite(X).all()
        v, f = _posed_body(body, pose, transl)
        s = igl.signed_distance(X, v, f)[0]
        assert np.mean(s >= PENETRATION_M) >= 0.99, f"{outfit}/{name}: max penetration {-s.min() * 1000:.1f} mm"


def _crossing_x(v, f, h, z):
    """x of the points where the skirt's section at height h crosses the line z = const (near the front/back)."""
    a, b = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).T
    c = (v[a, 1] < h) != (v[b, 1] < h)
    t = (h - v[a[c], 1]) / (v[b[c], 1] - v[a[c], 1])
    return v[a[c]] + t[:, None] * (v[b[c]] - v[a[c]])


def test_skirt_never_splits(anny_build, poses, skirt):
    """Points between the knees at mid-thigh height lie inside the skirt's cross-section loop."""
    body = anny_build.body
    for name, (pose, transl) in poses.items():
        if name == "knee-raise":
            continue  # a thigh raised to the horizontal has no mid-thigh height
        v, f = pose_outfit(skirt, body, pose, transl)[1]
        kin = body.kinematics(pose.double(), transl.double())
        J = kin.joints[0].numpy()
        hip = J[[body.joint_index("left_hip"), body.joint_index("right_hip")]]
        knee = J[[body.joint_index("left_knee"), body.joint_index("right_knee")]]
        h = 0.5 * (hip[:, 1].mean() + knee[:, 1].mean())
        p = _crossing_x(v, f, h, 0.0)  # (K, 3) section points, a closed loop around both legs
        centre = 0.5 * (knee[0] + knee[1])
        for q in (centre, 0.75 * knee[0] + 0.25 * knee[1], 0.25 * knee[0] + 0.75 * knee[1]):
            ang = np.arctan2(p[:, 2] - q[2], p[:, 0] - q[0])
            # enclosed: the loop's points surround q in every direction (no sector without cloth)
            hist = np.histogram(ang, bins=12, range=(-math.pi, math.pi))[0]
            assert (hist > 0).all(), f"{name}: the skirt does not surround the point between the knees"


def test_folds_grow_with_bend(anny_build):
    body = anny_build.body
    o = embedded_outfit("tights", anny_build)
    j = body.joint_index("left_elbow")
    off = DeformOptions(folds=False, collision=False)
    on = DeformOptions(collision=False)
    disp = []
    for deg in (10.0, 90.0):
        pose = torch.zeros(body.num_joints, 3, dtype=torch.float64)
        d = body.joints[body.joint_index("left_wrist")] - body.joints[j]
        axis = torch.linalg.cross(d, torch.tensor([0.0, 0.0, 1.0], dtype=d.dtype))
        pose[j] = axis / axis.norm() * math.radians(deg)  # a pure swing of the forearm
        theta = bend_angles(body, _local(pose))["left_elbow"][0]
        assert theta == pytest.approx(math.radians(deg), abs=0.05)
        a = pose_outfit(o, body, pose, options=off)[0][0]
        b = pose_outfit(o, body, pose, options=on)[0][0]
        near = np.linalg.norm(o.garments[0].vertices - body.joints[j].numpy(), axis=1) < 0.06
        disp.append(np.linalg.norm(b - a, axis=1)[near].max())
    assert disp[1] > 2 * disp[0] > 0


def _local(pose):
    from fite.body.rotations import axis_angle_to_matrix

    return axis_angle_to_matrix(pose).numpy()


def test_pure_function_of_pose(anny_build, poses, skirt):
    pose, transl = poses["walk"]
    a = pose_outfit(skirt, anny_build.body, pose, transl)
    b = pose_outfit(skirt, anny_build.body, pose.numpy(), transl.numpy())
    for (va, fa), (vb, fb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(va, vb)
        np.testing.assert_array_equal(fa, fb)


def test_body_visible_removes_hidden(anny_build, skirt):
    body = anny_build.body
    v, f = pose_body_visible(skirt, body, body.zero_pose())
    assert v.shape == (body.num_vertices, 3)
    assert 0 < len(f) < body.faces.shape[0]
    hidden = np.zeros(body.num_vertices, bool)
    hidden[skirt.hidden_body_vertices] = True
    assert not hidden[f].all(1).any()


@pytest.mark.parametrize("outfit", ["tights", "skirt"])
def test_collision_in_a_self_intersecting_squat(anny_build, outfit):
    """A deep squat makes the skinned body self-intersect (thighs into the belly): the garment stays
    outside the body's volume (winding-number sign), not only outside the nearest face."""
    body = anny_build.body
    pose = torch.zeros(body.num_joints, 3, dtype=torch.float64)
    for side in ("left", "right"):
        pose[body.joint_index(f"{side}_hip")] = torch.tensor([-2.2, 0.0, 0.0])
        pose[body.joint_index(f"{side}_knee")] = torch.tensor([2.3, 0.0, 0.0])
    v, f = _posed_body(body, pose, torch.zeros(3))
    X = np.concatenate([x for x, _ in pose_outfit(embedded_outfit(outfit, anny_build), body, pose)])
    sign = igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER
    s = igl.signed_distance(X, v, f, sign)[0]
    assert np.mean(s >= PENETRATION_M) >= 0.99, f"{outfit}: max penetration {-s.min() * 1000:.1f} mm"


def test_hull_exit_on_a_square():
    """Ray exits of the 2-D hull against the analytic square [-1, 1]²."""
    from fite.synth.deform import _hull_equations, _hull_exit

    square = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [0.2, 0.3]])
    eq = _hull_equations(square, np.zeros((1, 2)))
    origins = np.array([[0.0, 0.0], [0.0, 0.0], [0.5, 0.0], [0.0, -0.5]])
    dirs = np.array([[1.0, 0.0], [math.sqrt(0.5), math.sqrt(0.5)], [1.0, 0.0], [0.0, -1.0]])
    np.testing.assert_allclose(_hull_exit(eq, origins, dirs), [1.0, math.sqrt(2.0), 0.5, 0.5], atol=1e-12)
    assert _hull_equations(square[:2], np.zeros((1, 2))) is None  # degenerate: no hull, no push
    np.testing.assert_array_equal(_hull_exit(None, origins, dirs), 0.0)


def test_slice_edges_of_a_cube():
    """The slice of a cube's 3-D hull edges at mid-height gives the 4 vertical edges' midpoints."""
    from fite.synth.deform import _hull_edges, _slice_edges

    cube = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 2.0) for z in (0.0, 1.0)])
    pts = _slice_edges(_hull_edges(cube), 0.5)
    corners = {(0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (1.0, 1.0)}
    assert corners <= {tuple(np.round(p, 9)) for p in pts}  # the 4 vertical edges (diagonals add more)
    assert (pts >= -1e-12).all() and (pts <= 1 + 1e-12).all()


def _kneel_and_high_knee(body):
    kneel = torch.zeros(body.num_joints, 3, dtype=torch.float64)
    kneel[body.joint_index("right_hip")] = torch.tensor([-1.5, 0.0, 0.0])  # front thigh horizontal
    kneel[body.joint_index("right_knee")] = torch.tensor([1.5, 0.0, 0.0])  # front shin vertical
    kneel[body.joint_index("left_knee")] = torch.tensor([1.5, 0.0, 0.0])  # back shin on the floor
    high = torch.zeros(body.num_joints, 3, dtype=torch.float64)
    high[body.joint_index("right_hip")] = torch.tensor([-1.55, 0.0, 0.0])  # knee at the hips' height
    high[body.joint_index("right_knee")] = torch.tensor([1.55, 0.0, 0.0])
    return {"kneel": kneel, "high-knee": high}


@pytest.mark.parametrize("outfit", ["skirt", "long-dress"])
def test_drape_spans_the_legs_when_a_knee_is_raised(anny_build, outfit):
    """A raised knee (a kneel, a high knee): the hanging cloth falls from the thigh and spans the legs,
    so points between the knee joints and between the mid-thighs lie inside the garments (winding
    number of their union > 1/2). Without the drape step the cloth leaves an opening under the thigh."""
    body = anny_build.body
    o = embedded_outfit(outfit, anny_build)
    t = np.linspace(0.1, 0.9, 9)[:, None]
    for name, pose in _kneel_and_high_knee(body).items():
        J = body.kinematics(pose, torch.zeros(3, dtype=torch.float64)).joints[0].numpy()
        at = {n: J[body.joint_index(n)] for n in ("left_hip", "right_hip", "left_knee", "right_knee")}
        mid = [0.5 * (at[f"{s}_hip"] + at[f"{s}_knee"]) for s in ("left", "right")]
        P = np.concatenate([at["left_knee"] + t * (at["right_knee"] - at["left_knee"]), mid[0] + t * (mid[1] - mid[0])])

        w = _cloth_winding(o, body, pose, P, DeformOptions())
        assert (w > 0.5).all(), f"{outfit}/{name}: {int((w <= 0.5).sum())} of {len(P)} points outside the cloth"
        assert (_cloth_winding(o, body, pose, P, DeformOptions(drape=False)) <= 0.5).any(), \
            f"{outfit}/{name}: the test needs the drape"


def _cloth_winding(outfit, body, pose, points, options):
    """Winding number of the union of the posed garments at ``points``."""
    out = pose_outfit(outfit, body, pose, options=options)
    offsets = np.cumsum([0] + [len(v) for v, _ in out])[:-1]
    V = np.concatenate([v for v, _ in out])
    F = np.concatenate([f + k for (_, f), k in zip(out, offsets, strict=True)])
    return igl.fast_winding_number(V, F, points)
