"""Retargeting CMU BVH files onto a T-pose and an A-pose body; resampling of pose sequences.

The reference is computed here, not by the module: BVH world rotations as a naive product of the
reader's local rotations down each chain, bone directions from BVH joint positions, and the root
scale from the hip→knee→ankle lengths of both skeletons.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fite.body.skinned_body import SMPL_JOINT_NAMES
from fite.errors import BodyModelError
from fite.motion.retarget import build_retarget_map, resample_sequence, retarget_bvh
from fite.motion.sequence import MotionSequence

ROT_TOL_DEG = 3.0  # bound on the 5th–95th percentile of the world-rotation error
ROOT_TOL_M = 0.01  # root trajectory
COS_MIN = 0.999  # posed limb directions, body vs BVH

# SMPL joint -> BVH joint whose WORLD rotation drives it (the upper neck joint for the neck).
ROT_JOINT = {
    "motionbuilder": dict(zip(
        SMPL_JOINT_NAMES,
        "Hips LeftUpLeg RightUpLeg LowerBack LeftLeg RightLeg Spine LeftFoot RightFoot Spine1 LeftToeBase "
        "RightToeBase Neck1 LeftShoulder RightShoulder Head LeftArm RightArm LeftForeArm RightForeArm "
        "LeftHand RightHand LeftFingerBase RightFingerBase".split(), strict=True)),
    "3dsmax": dict(zip(
        SMPL_JOINT_NAMES,
        "Hips LeftHip RightHip lowerback LeftKnee RightKnee Chest LeftAnkle RightAnkle Chest2 LeftToe "
        "RightToe Neck LeftCollar RightCollar Head LeftShoulder RightShoulder LeftElbow RightElbow "
        "LeftWrist RightWrist lhand rhand".split(), strict=True)),
}
# Limbs: (body joint, body child) with the BVH joints at both ends.
LIMBS = {
    "motionbuilder": {("left_hip", "left_knee"): ("LeftUpLeg", "LeftLeg"),
                      ("left_knee", "left_ankle"): ("LeftLeg", "LeftFoot"),
                      ("right_hip", "right_knee"): ("RightUpLeg", "RightLeg"),
                      ("right_knee", "right_ankle"): ("RightLeg", "RightFoot"),
                      ("left_ankle", "left_foot"): ("LeftFoot", "LeftToeBase"),
                      ("left_shoulder", "left_elbow"): ("LeftArm", "LeftForeArm"),
                      ("left_elbow", "left_wrist"): ("LeftForeArm", "LeftHand"),
                      ("right_shoulder", "right_elbow"): ("RightArm", "RightForeArm"),
                      ("right_elbow", "right_wrist"): ("RightForeArm", "RightHand"),
                      ("left_collar", "left_shoulder"): ("LeftShoulder", "LeftArm")},
    "3dsmax": {("left_hip", "left_knee"): ("LeftHip", "LeftKnee"),
               ("left_knee", "left_ankle"): ("LeftKnee", "LeftAnkle"),
               ("right_hip", "right_knee"): ("RightHip", "RightKnee"),
               ("right_knee", "right_ankle"): ("RightKnee", "RightAnkle"),
               ("right_ankle", "right_foot"): ("RightAnkle", "RightToe"),
               ("left_shoulder", "left_elbow"): ("LeftShoulder", "LeftElbow"),
               ("left_elbow", "left_wrist"): ("LeftElbow", "LeftWrist"),
               ("right_shoulder", "right_elbow"): ("RightShoulder", "RightElbow"),
               ("right_elbow", "right_wrist"): ("RightElbow", "RightWrist"),
               ("right_collar", "right_shoulder"): ("RightCollar", "RightShoulder")},
}
LEGS = {"motionbuilder": ("UpLeg", "Leg", "Foot"), "3dsmax": ("Hip", "Knee", "Ankle")}


def _bvh_world_naive(bvh):
    """World rotations and positions by walking each joint's chain from the root (no shared state)."""
    T, J = bvh.rotations.shape[:2]
    W = np.zeros((T, J, 3, 3))
    x = np.zeros((T, J, 3))
    for j in range(J):
        chain = [j]
        while bvh.parents[chain[-1]] >= 0:
            chain.append(int(bvh.parents[chain[-1]]))
        R = np.broadcast_to(np.eye(3), (T, 3, 3)).copy()
        p = np.zeros((T, 3))
        for k in reversed(chain):
            p = p + (R @ bvh.translations[:, k, :, None])[..., 0]
            R = R @ bvh.rotations[:, k]
        W[:, j], x[:, j] = R, p
    return W, x


def _angle_deg(R):
    c = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def _leg_scale(bvh, body, variant):
    rest = bvh.rest_positions()
    names = list(bvh.names)
    up, kn, an = LEGS[variant]
    lb = sum(np.linalg.norm(rest[names.index(f"{s}{kn}")] - rest[names.index(f"{s}{up}")])
             + np.linalg.norm(rest[names.index(f"{s}{an}")] - rest[names.index(f"{s}{kn}")])
             for s in ("Left", "Right"))
    J = body.joints.numpy()
    ix = body.joint_index
    lm = sum(np.linalg.norm(J[ix(f"{s}_knee")] - J[ix(f"{s}_hip")])
             + np.linalg.norm(J[ix(f"{s}_ankle")] - J[ix(f"{s}_knee")]) for s in ("left", "right"))
    return lm / lb


def _check_retarget(bvh, body, variant, label):
    seq = retarget_bvh(bvh, body)
    T = bvh.num_frames
    assert seq.poses.shape == (T, body.num_joints, 3) and seq.poses.dtype == torch.float64
    assert seq.transl.shape == (T, 3) and seq.fps == 120.0
    assert seq.body_hash == body.hash and seq.joint_names == body.joint_names
    seq.validate()
    m = build_retarget_map(bvh, body)
    assert m.variant == variant
    kin = body.kinematics(seq.poses, seq.transl)
    G = kin.G[..., :3, :3].numpy()  # (T, J, 3, 3)
    W_b, x_b = _bvh_world_naive(bvh)
    errs = np.zeros((T, body.num_joints))
    for name, bname in ROT_JOINT[variant].items():
        j, b = body.joint_index(name), bvh.names.index(bname)
        errs[:, j] = _angle_deg(np.swapaxes(W_b[:, b], -1, -2) @ G[:, j] @ m.align[j].T)
    p5, p95, worst = np.percentile(errs, 5), np.percentile(errs, 95), errs.max()
    t_worst, j_worst = np.unravel_index(errs.argmax(), errs.shape)
    print(f"\n{label}: rotation error p5 {p5:.2e} p95 {p95:.2e} max {worst:.2e} deg "
          f"(frame {t_worst}, {body.joint_names[j_worst]})")
    assert p95 < ROT_TOL_DEG and p5 < ROT_TOL_DEG

    scale = _leg_scale(bvh, body, variant)
    root_err = np.linalg.norm(kin.joints[:, 0].numpy() - x_b[:, 0] * scale, axis=-1)
    print(f"{label}: root error max {root_err.max():.2e} m (frame {root_err.argmax()}), scale {scale:.5f} m/unit")
    assert root_err.max() < ROOT_TOL_M

    x = kin.joints.numpy()
    cos_all = []
    for (a, c), (ba, bc) in LIMBS[variant].items():
        d_body = x[:, body.joint_index(c)] - x[:, body.joint_index(a)]
        d_bvh = x_b[:, bvh.names.index(bc)] - x_b[:, bvh.names.index(ba)]
        cos = (d_body * d_bvh).sum(-1) / np.linalg.norm(d_body, axis=-1) / np.linalg.norm(d_bvh, axis=-1)
        cos_all.append(cos.min())
        assert cos.min() > COS_MIN, f"{a}->{c}: cosine {cos.min():.5f} at frame {cos.argmin()}"
    print(f"{label}: limb direction cosine min {min(cos_all):.7f}")
    return seq


def test_mb_on_tpose_body(cmu_mb, smpl_like):
    _check_retarget(cmu_mb, smpl_like, "motionbuilder", "cmu_01_01 -> smpl-like")


def test_max_on_tpose_body(cmu_max, smpl_like):
    _check_retarget(cmu_max, smpl_like, "3dsmax", "cmu_131_01 -> smpl-like")


def test_mb_on_apose_body(cmu_mb, apose_body):
    _check_retarget(cmu_mb, apose_body, "motionbuilder", "cmu_01_01 -> A-pose")


def test_max_on_apose_body(cmu_max, apose_body):
    _check_retarget(cmu_max, apose_body, "3dsmax", "cmu_131_01 -> A-pose")


def test_rest_pose_bodies_agree(cmu_max, smpl_like, apose_body):
    """Posed joints do not depend on the body's rest pose (same skeleton, arms re-posed)."""
    a = retarget_bvh(cmu_max.select(slice(0, None, 50)), smpl_like)
    b = retarget_bvh(cmu_max.select(slice(0, None, 50)), apose_body)
    xa = smpl_like.kinematics(a.poses, a.transl).joints
    xb = apose_body.kinematics(b.poses, b.transl).joints
    torch.testing.assert_close(xa, xb, atol=1e-9, rtol=0)


def test_bvh_rest_pose_maps_to_bvh_rest_directions(cmu_mb, smpl_like):
    """At the BVH rest pose the body's arms lie along the BVH rest (T-pose) arm directions."""
    bvh = cmu_mb.select(slice(0, 1))
    bvh = type(bvh)(**{**bvh.__dict__, "rotations": np.broadcast_to(np.eye(3), bvh.rotations.shape).copy()})
    seq = retarget_bvh(bvh, smpl_like)
    x = smpl_like.kinematics(seq.poses).joints[0].numpy()
    arm = x[smpl_like.joint_index("left_elbow")] - x[smpl_like.joint_index("left_shoulder")]
    off = cmu_mb.offsets[cmu_mb.names.index("LeftForeArm")]
    assert arm @ off / np.linalg.norm(arm) / np.linalg.norm(off) > 1 - 1e-12


def test_missing_joints(cmu_mb, smpl_like):
    import dataclasses

    renamed = dataclasses.replace(smpl_like, joint_names=tuple(f"j{i}" for i in range(24)), _hash=[])
    with pytest.raises(BodyModelError, match="no joint named 'pelvis'"):
        retarget_bvh(cmu_mb, renamed)


def test_unmapped_joints_keep_rest(cmu_mb, smpl_like):
    import dataclasses

    names = list(smpl_like.joint_names)
    names[smpl_like.joint_index("left_elbow")] = "extra_elbow"
    body = dataclasses.replace(smpl_like, joint_names=tuple(names), _hash=[])
    seq = retarget_bvh(cmu_mb.select(slice(0, 100)), body)
    torch.testing.assert_close(seq.poses[:, names.index("extra_elbow")], torch.zeros(100, 3, dtype=torch.float64))


def _random_seq(T=41, J=5, fps=120.0, seed=0):
    rng = np.random.default_rng(seed)
    poses = torch.from_numpy(rng.uniform(-1, 1, (T, J, 3)))
    transl = torch.from_numpy(rng.normal(size=(T, 3)))
    return MotionSequence(poses, transl, fps, tuple(f"j{i}" for i in range(J)), "0" * 16, "r")


def test_resample_every_fourth():
    seq = _random_seq()
    out = resample_sequence(seq, 30.0)
    assert out.num_frames == 11 and out.fps == 30.0
    assert torch.equal(out.poses, seq.poses[::4]) and torch.equal(out.transl, seq.transl[::4])


def test_resample_midpoints_slerp():
    from fite.body.rotations import axis_angle_to_matrix, geodesic_angle

    seq = _random_seq(T=9, fps=10.0)
    out = resample_sequence(seq, 20.0)
    assert out.num_frames == 17
    R = axis_angle_to_matrix(seq.poses)
    Rm = axis_angle_to_matrix(out.poses[1::2])
    full = geodesic_angle(R[:-1], R[1:])
    torch.testing.assert_close(geodesic_angle(R[:-1], Rm), full / 2, atol=1e-9, rtol=0)
    torch.testing.assert_close(geodesic_angle(Rm, R[1:]), full / 2, atol=1e-9, rtol=0)
    torch.testing.assert_close(out.transl[1::2], (seq.transl[:-1] + seq.transl[1:]) / 2)


def test_retarget_fps(cmu_max, smpl_like):
    seq = retarget_bvh(cmu_max, smpl_like, fps=30.0)
    assert seq.num_frames == (994 - 1) // 4 + 1 and seq.fps == 30.0
    full = retarget_bvh(cmu_max, smpl_like)
    torch.testing.assert_close(seq.poses, full.poses[::4], atol=0, rtol=0)


@pytest.mark.slow
def test_on_anny(request, cmu_mb, cmu_max):
    """The embedded Anny body rests in an A-pose: the same guarantees hold on it."""
    pytest.importorskip("fite.body.anny")
    body = request.getfixturevalue("anny_body")
    _check_retarget(cmu_mb, body, "motionbuilder", "cmu_01_01 -> Anny")
    _check_retarget(cmu_max, body, "3dsmax", "cmu_131_01 -> Anny")


def test_align_floor(cmu_max, apose_body):
    """A body whose pelvis sits higher above its feet floats; align_floor puts its feet down."""
    import dataclasses

    J = apose_body.joints.clone()
    legs = [apose_body.joint_index(n) for n in ("left_hip", "right_hip")]
    J[legs, 1] -= 0.08  # hips (and everything below) 8 cm lower under the pelvis
    below = [j for j in range(24) if any(a in legs for a in _ancestors(apose_body, j))]
    J[below, 1] -= 0.08
    body = dataclasses.replace(apose_body, joints=J, _hash=[])
    feet = [body.joint_index(n) for n in ("left_ankle", "right_ankle", "left_foot", "right_foot")]
    lows = []
    for align in (False, True):
        seq = retarget_bvh(cmu_max, body, align_floor=align)
        x = body.kinematics(seq.poses, seq.transl).joints.numpy()
        lows.append(np.percentile(x[:, feet, 1].min(1), 5))
    ref = retarget_bvh(cmu_max, apose_body)
    x = apose_body.kinematics(ref.poses, ref.transl).joints.numpy()
    ref_low = np.percentile(x[:, feet, 1].min(1), 5)
    assert lows[0] == pytest.approx(ref_low - 0.08, abs=1e-3)
    _, x_b = _bvh_world_naive(cmu_max)
    bfeet = [cmu_max.names.index(n) for n in ("LeftAnkle", "RightAnkle", "LeftToe", "RightToe")]
    bvh_low = np.percentile(x_b[:, bfeet, 1].min(1) * _leg_scale(cmu_max, body, "3dsmax"), 5)
    assert lows[1] == pytest.approx(bvh_low, abs=1e-3)


def _ancestors(body, j):
    par = body.parents.tolist()
    out = []
    while par[j] >= 0:
        j = par[j]
        out.append(j)
    return out
