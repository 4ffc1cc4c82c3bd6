"""Body fitting to raw scans: poses and shape recovered from synthetic clothed scans of a known body
(turned about the up axis and moved at random), the body kept inside the cloth, and the frame
detection (up axis, units) and normals of raw files."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from fite.body import axis_angle_to_matrix
from fite.body.shape_space import LinearShapeSpace
from fite.data.importers.body_fit import BodyFitSettings, FitScan, fit_body, joint_limits
from fite.geometry.sampling import sample_surface
from fite.testing import dense_body, procedural_poses, smpl_like_body

CLOTH_M = 0.01  # the synthetic cloth's distance outside the skin


@pytest.fixture(scope="module")
def body():
    return dense_body(smpl_like_body())


_poses = procedural_poses


def _scans(body, pose: torch.Tensor, seed: int, cloth: float = CLOTH_M) -> tuple[list[FitScan], list[tuple]]:
    """Points of the posed body pushed ``cloth`` metres out along their normals, each frame turned by a random
    angle about +Y and moved; returns the scans and each frame's (rotation, shift)."""
    rng = np.random.default_rng(seed)
    verts = body.posed_vertices(pose).numpy()
    scans, moves = [], []
    for i, v in enumerate(verts):
        s = sample_surface(v, body.faces.numpy(), 4000, rng=rng)
        yaw = rng.uniform(0, 2 * math.pi)
        R = axis_angle_to_matrix(torch.tensor([0.0, yaw, 0.0], dtype=torch.float64)).numpy()
        t = rng.uniform(-1.0, 1.0, 3)
        pts = (s.points + cloth * s.normals) @ R.T + t
        scans.append(FitScan(f"{i:03d}", pts, s.normals @ R.T))
        moves.append((R, t))
    return scans, moves


def _true_joints(body, pose, moves) -> np.ndarray:
    J = body.kinematics(pose).joints.numpy()
    return np.stack([J[i] @ R.T + t for i, (R, t) in enumerate(moves)])


def _finish(fit, body, pose, moves, scans):
    """The residuals of the true bodies, measured as the fit's are."""
    from fite.body import matrix_to_axis_angle
    from fite.data.importers import body_fit

    root = body.joints[0].numpy()
    true_pose = pose.clone()
    transl = []
    for i, (R, t) in enumerate(moves):
        true_pose[i, 0] = matrix_to_axis_angle(torch.from_numpy(R) @ axis_angle_to_matrix(pose[i, 0]))
        transl.append(torch.from_numpy(R @ root - root + t))
    prob = body_fit._Problem(LinearShapeSpace.fixed(body), scans, SETTINGS)
    return body_fit._finish(prob, fit.shape, true_pose, torch.stack(transl), fit.start, [])


SETTINGS = BodyFitSettings(scan_points=1500, body_points=1500, search_iterations=40, iterations=150,
                           yaw_candidates=8, search_keep=2)


def test_fit_recovers_poses_of_turned_and_moved_scans(body):
    pose = _poses(body, 3, seed=1)
    scans, moves = _scans(body, pose, seed=2)
    fit = fit_body(LinearShapeSpace.fixed(body), scans, SETTINGS)
    err = np.linalg.norm(body.kinematics(fit.poses, fit.transl).joints.numpy() - _true_joints(body, pose, moves), axis=-1)
    inner = [j for j in range(body.num_joints) if j in set(body.parents.tolist())]  # joints with children
    per_frame = err[:, inner].mean(1)
    assert np.median(per_frame) < 0.02 and per_frame.max() < 0.06, per_frame  # crossed arms are the hard frame
    # the fit explains the scans nearly as well as the true bodies do, and keeps the body inside as they do
    # (spheres and tubes overlap: some vertices lie inside another part, beside its cloth, even in the truth)
    truth = _finish(fit, body, pose, moves, scans)
    assert (fit.scan_to_body_mm <= 1.3 * truth.scan_to_body_mm).all(), (fit.scan_to_body_mm, truth.scan_to_body_mm)
    assert fit.outside_share.mean() <= 4 * truth.outside_share.mean(), (fit.outside_share, truth.outside_share)
    assert len(fit.start) == 3 and fit.history[-1] < fit.history[0]


@pytest.mark.slow
def test_fit_recovers_a_shape_parameter(body):
    """A linear space whose one direction scales the body about its pelvis: the true scale is found from
    skin-tight scans (with cloth over it, any smaller body also fits inside: the scale is then a bound)."""
    c = body.joints[0]
    space = LinearShapeSpace(body, (body.vertices - c)[None].clone(), (body.joints - c)[None].clone(), label="scale")
    truth = torch.tensor([0.08], dtype=torch.float64)
    pose = _poses(body, 3, seed=3)
    scans, _ = _scans(space.body(truth), pose, seed=4, cloth=0.0)
    fit = fit_body(space, scans, dataclasses.replace(SETTINGS, w_body=1.0))  # skin-tight: both directions count
    assert abs(float(fit.shape[0]) - 0.08) < 0.015, fit.shape
    assert space.describe(fit.shape)["scale"][0] == pytest.approx(float(fit.shape[0]), abs=1e-6)


def test_joint_limits_by_name():
    lim = joint_limits(("pelvis", "left_knee", "spine1", "mystery"))
    assert math.isinf(float(lim[0])) and float(lim[1]) == pytest.approx(2.6)
    assert float(lim[2]) == pytest.approx(0.6) and float(lim[3]) == pytest.approx(1.0)


def test_settings_are_checked():
    from fite.errors import ConfigError

    with pytest.raises(ConfigError, match="height"):
        BodyFitSettings(height_m=170.0).validate()
    with pytest.raises(ConfigError, match="iterations"):
        BodyFitSettings(iterations=0).validate()


def test_sequence_choice_is_the_cheapest_path():
    import itertools

    from fite.data.importers.body_fit import _sequence_choice

    rng = np.random.default_rng(5)
    rows_of = [np.arange(3 * f, 3 * f + 3) for f in range(4)]
    energy = torch.from_numpy(rng.uniform(0.4, 0.6, 12))
    root = torch.zeros(12, 3, dtype=torch.float64)
    root[:, 1] = torch.from_numpy(rng.choice([0.0, 0.2, math.pi], 12))  # turns about +Y, some flipped

    def cost(path):
        angles = [abs(float(root[a, 1] - root[b, 1])) for a, b in itertools.pairwise(path)]
        return sum(float(energy[r]) for r in path) + 0.1 * sum(a * a for a in angles)

    best = min(itertools.product(*rows_of), key=cost)
    assert _sequence_choice(energy, root, rows_of, 0.1) == list(best)
    alone = _sequence_choice(energy, root, rows_of, 0.0)
    assert alone == [int(r[int(torch.argmin(energy[r]))]) for r in rows_of]
