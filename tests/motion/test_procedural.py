"""Procedural motions: shapes, finiteness, periodicity, plausible joint ranges, feet on the ground."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fite.errors import BodyModelError, ConfigError
from fite.motion.procedural import list_procedural, procedural_motion, procedural_period

FPS = 30.0
PERIODIC_ATOL = 1e-9  # the same phase gives the same pose up to float64 round-off
GROUND_TOL_M = 0.02  # lowest foot joint stays at its standing height
REQUIRED = {"walk", "arm-swing", "squat", "torso-twist"}


def test_list():
    motions = list_procedural()
    assert REQUIRED <= set(motions)
    assert all(isinstance(d, str) and d for d in motions.values())


@pytest.mark.parametrize("name", sorted(REQUIRED))
def test_shapes_and_periodicity(smpl_like, name):
    seq = procedural_motion(name, smpl_like, seconds=4.0, fps=FPS)
    assert seq.poses.shape == (120, 24, 3) and seq.transl.shape == (120, 3)
    assert seq.poses.dtype == torch.float64 and seq.fps == FPS and seq.name == name
    assert seq.body_hash == smpl_like.hash
    seq.validate()
    n = round(procedural_period(name) * FPS)
    from fite.body.rotations import axis_angle_to_matrix, geodesic_angle

    R = axis_angle_to_matrix(seq.poses)
    assert float(geodesic_angle(R[:-n], R[n:]).max()) < PERIODIC_ATOL
    dy = seq.transl[n:, 1] - seq.transl[:-n, 1]
    assert float(dy.abs().max()) < PERIODIC_ATOL
    # Smooth: no joint turns more than ~10° between consecutive frames at 30 fps.
    assert float(geodesic_angle(R[:-1], R[1:]).max()) < np.radians(10)
    # Deterministic.
    again = procedural_motion(name, smpl_like, seconds=4.0, fps=FPS)
    assert torch.equal(again.poses, seq.poses) and torch.equal(again.transl, seq.transl)


@pytest.mark.parametrize("name", sorted(REQUIRED))
def test_plausible(smpl_like, name):
    seq = procedural_motion(name, smpl_like)
    # smpl_like rests in a T-pose, so its poses are SMPL angles: knees flex about +X only.
    for knee in ("left_knee", "right_knee"):
        aa = seq.poses[:, smpl_like.joint_index(knee)]
        assert float(aa[:, 0].min()) >= -1e-9
        assert float(aa[:, 1:].abs().max()) < 1e-9
        assert float(aa.norm(dim=-1).max()) < np.radians(120)
    assert float(seq.poses.norm(dim=-1).max()) < np.radians(120)  # no joint turned wildly
    x = smpl_like.kinematics(seq.poses, seq.transl).joints.numpy()
    feet = [smpl_like.joint_index(n) for n in ("left_ankle", "right_ankle", "left_foot", "right_foot")]
    lowest = x[:, feet, 1].min(1)
    assert np.ptp(lowest) < GROUND_TOL_M
    head = x[:, smpl_like.joint_index("head"), 1]
    assert head.min() > lowest.max() + 0.5  # upright throughout
    # Hands stay below the head.
    wrists = x[:, [smpl_like.joint_index("left_wrist"), smpl_like.joint_index("right_wrist")], 1]
    assert (wrists < head[:, None]).all()


def test_walk_moves_forward(smpl_like):
    seq = procedural_motion("walk", smpl_like, seconds=2.4)
    v = float(seq.transl[-1, 2] - seq.transl[0, 2]) / 2.4
    assert 0.5 < v < 2.0  # m/s, a walking pace


def test_same_world_pose_on_apose_body(smpl_like, apose_body):
    """Defined on the T-pose, so a body resting in an A-pose makes the same movement."""
    for name in sorted(REQUIRED):
        a = procedural_motion(name, smpl_like, seconds=1.0)
        b = procedural_motion(name, apose_body, seconds=1.0)
        xa = smpl_like.kinematics(a.poses, a.transl).joints
        xb = apose_body.kinematics(b.poses, b.transl).joints
        torch.testing.assert_close(xa, xb, atol=1e-9, rtol=0)


def test_errors(smpl_like, tiny):
    with pytest.raises(ConfigError, match="'moonwalk' is unknown; expected one of .*walk"):
        procedural_motion("moonwalk", smpl_like)
    with pytest.raises(ConfigError, match="seconds=0"):
        procedural_motion("walk", smpl_like, seconds=0)
    with pytest.raises(BodyModelError, match="needs joint.*left_shoulder"):
        procedural_motion("arm-swing", tiny)
    seq = procedural_motion("walk", tiny, seconds=1.0)  # optional joints absent: still works
    assert seq.poses.shape == (30, tiny.num_joints, 3)


@pytest.mark.slow
def test_on_anny(request):
    pytest.importorskip("fite.body.anny")
    body = request.getfixturevalue("anny_body")
    for name in sorted(REQUIRED):
        seq = procedural_motion(name, body)
        seq.validate()
        x = body.kinematics(seq.poses, seq.transl).joints.numpy()
        feet = [body.joint_index(n) for n in ("left_ankle", "right_ankle", "left_foot", "right_foot")]
        assert np.ptp(x[:, feet, 1].min(1)) < GROUND_TOL_M
        assert (x[:, body.joint_index("head"), 1] > x[:, feet, 1].max(1) + 0.5).all()


def test_a_pose_is_still_with_canonical_legs_and_lowered_arms(smpl_like):
    seq = procedural_motion("a-pose", smpl_like, seconds=0.5, fps=FPS)
    assert torch.equal(seq.poses[0].expand_as(seq.poses), seq.poses)  # held still
    x = smpl_like.kinematics(seq.poses[0], seq.transl[0]).joints[0].numpy()
    c = smpl_like.kinematics(smpl_like.canonical_pose(15.0)).joints[0].numpy()
    ji = smpl_like.joint_index
    for side in ("left", "right"):
        # legs: the canonical Da-pose spread (joints equal up to the root translation)
        for j in (f"{side}_knee", f"{side}_ankle"):
            np.testing.assert_allclose(x[ji(j)] - x[ji(f"{side}_hip")], c[ji(j)] - c[ji(f"{side}_hip")], atol=1e-9)
        # arms: the upper arm 45° below horizontal
        upper = x[ji(f"{side}_elbow")] - x[ji(f"{side}_shoulder")]
        assert np.degrees(np.arcsin(-upper[1] / np.linalg.norm(upper))) == pytest.approx(45.0, abs=0.5)


def test_range_of_motion_passes_through_its_key_poses(smpl_like):
    from fite.body.rotations import axis_angle_to_matrix, geodesic_angle
    from fite.motion.procedural import ROM_KEY_S

    period = procedural_period("range-of-motion")
    assert period == pytest.approx(18 * ROM_KEY_S)
    fps = 48.0  # every key pose falls on a frame
    seq = procedural_motion("range-of-motion", smpl_like, seconds=period, fps=fps)
    seq.validate()
    R = axis_angle_to_matrix(seq.poses)
    assert float(geodesic_angle(R[:-1], R[1:]).max()) < np.radians(12) * FPS / fps  # smooth: < 12° at 30 fps
    x = smpl_like.kinematics(seq.poses, seq.transl).joints.numpy()
    ji = smpl_like.joint_index
    feet = [ji(n) for n in ("left_ankle", "right_ankle", "left_foot", "right_foot")]
    assert np.ptp(x[:, feet, 1].min(1)) < GROUND_TOL_M  # the lowest foot stays on the ground
    key = lambda k: int(round(k * ROM_KEY_S * fps))  # noqa: E731  frame where key pose k is held
    stand = x[key(0)]
    # key 1: both wrists above the head; key 10: the left knee at hip height; key 12: a deep squat
    assert (x[key(1), [ji("left_wrist"), ji("right_wrist")], 1] > x[key(1), ji("head"), 1]).all()
    assert x[key(10), ji("left_knee"), 1] > x[key(10), ji("left_hip"), 1] - 0.1
    assert x[key(12), ji("pelvis"), 1] < stand[ji("pelvis"), 1] - 0.2
    # key 13: the left foot out to the side (+X) by more than 25 cm from the right
    assert x[key(13), ji("left_ankle"), 0] - x[key(13), ji("right_ankle"), 0] > \
        stand[ji("left_ankle"), 0] - stand[ji("right_ankle"), 0] + 0.25
    # frames between keys blend two neighbours: the wrists rise steadily from key 0 to key 1
    wy = x[key(0):key(1) + 1, ji("left_wrist"), 1]
    assert np.all(np.diff(wy) > -1e-9)


def test_jumping_jacks_combine_arms_up_and_legs_apart(smpl_like):
    seq = procedural_motion("jumping-jacks", smpl_like, seconds=1.2, fps=FPS)
    x = smpl_like.kinematics(seq.poses, seq.transl).joints.numpy()
    ji = smpl_like.joint_index
    mid, rest = x[18], x[0]
    assert (mid[[ji("left_wrist"), ji("right_wrist")], 1] > mid[ji("head"), 1]).all()
    spread = lambda y: y[ji("left_ankle"), 0] - y[ji("right_ankle"), 0]  # noqa: E731
    assert spread(mid) > spread(rest) + 0.2
