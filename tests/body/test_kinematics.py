"""FK, LBS and inverse LBS against an independent per-vertex float64 loop and analytic facts."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from fite.body import (
    axis_angle_to_matrix,
    blend_transforms,
    forward_kinematics,
    geodesic_angle,
    matrix_to_axis_angle,
    rotation_between,
    skin_points,
    unskin_points,
)
from fite.testing import random_pose

ATOL_F64 = 1e-10  # float64 through chained 4x4 products
ATOL_F32 = 1e-6  # float32 rest reproduction at metre scale


def _reference_lbs(vertices, weights, joints, parents, pose, transl):
    """Independent reference: scipy rotations, recursive world frames, one 4x4 product per vertex."""
    J = len(parents)
    G = [None] * J
    for j in range(J):
        local = np.eye(4)
        local[:3, :3] = Rotation.from_rotvec(pose[j]).as_matrix()
        local[:3, 3] = joints[j] - (joints[parents[j]] if parents[j] >= 0 else 0)
        G[j] = local if parents[j] < 0 else G[parents[j]] @ local
    A = []
    for j in range(J):
        rest = np.eye(4)
        rest[:3, 3] = -joints[j]
        a = G[j] @ rest
        a[:3, 3] += transl
        A.append(a)
    out = np.empty_like(vertices)
    for i in range(len(vertices)):  # deliberately per vertex: the naive reference
        T = sum(weights[i, j] * A[j] for j in range(J))
        out[i] = (T @ np.append(vertices[i], 1.0))[:3]
    return out


def test_lbs_matches_per_vertex_loop(tiny):
    pose = random_pose(tiny.num_joints, scale=1.2, rng=np.random.default_rng(1))
    transl = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    ours = tiny.posed_vertices(pose, transl)
    assert ours.shape == (tiny.num_vertices, 3) and ours.dtype == torch.float64
    ref = _reference_lbs(
        tiny.vertices.numpy(),
        tiny.weights.numpy(),
        tiny.joints.numpy(),
        tiny.parents.tolist(),
        pose.numpy(),
        transl.numpy(),
    )
    assert np.abs(ours.numpy() - ref).max() <= ATOL_F64


def test_lbs_24_joints_batched(smpl_like):
    poses = random_pose(24, batch=5, scale=1.0, rng=np.random.default_rng(2))
    transl = torch.randn(5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    ours = smpl_like.posed_vertices(poses, transl)
    assert ours.shape == (5, smpl_like.num_vertices, 3)
    for b in (0, 4):
        ref = _reference_lbs(
            smpl_like.vertices.numpy(),
            smpl_like.weights.numpy(),
            smpl_like.joints.numpy(),
            smpl_like.parents.tolist(),
            poses[b].numpy(),
            transl[b].numpy(),
        )
        assert np.abs(ours[b].numpy() - ref).max() <= ATOL_F64


def test_zero_pose_is_rest(smpl_like):
    v64 = smpl_like.posed_vertices(smpl_like.zero_pose())
    assert (v64 - smpl_like.vertices).abs().max() <= 1e-12
    b32 = smpl_like.to(dtype=torch.float32)
    v32 = b32.posed_vertices(b32.zero_pose())
    assert v32.dtype == torch.float32
    assert (v32.double() - smpl_like.vertices).abs().max() <= ATOL_F32


def test_inverse_lbs_round_trip(smpl_like):
    pose = random_pose(24, batch=3, scale=1.0, rng=np.random.default_rng(3))
    kin = forward_kinematics(pose, smpl_like.joints, smpl_like.parents)
    x = smpl_like.vertices.expand(3, -1, -1)
    w = smpl_like.weights.expand(3, -1, -1)
    x_d = skin_points(x, w, kin.A)
    back = unskin_points(x_d, w, kin.A)
    assert (back - x).abs().max() <= 1e-6
    back32 = unskin_points(x_d.float(), w.float(), kin.A.float())
    assert (back32.double() - x).abs().max() <= 1e-5


def test_fk_joints_and_frames(smpl_like):
    pose = random_pose(24, batch=2, rng=np.random.default_rng(4))
    kin = forward_kinematics(pose, smpl_like.joints, smpl_like.parents)
    assert kin.A.shape == (2, 24, 4, 4) and kin.G.shape == (2, 24, 4, 4)
    # A maps each rest joint to its posed position.
    rest_h = torch.cat([smpl_like.joints, torch.ones(24, 1, dtype=torch.float64)], 1)
    mapped = (kin.A @ rest_h[None, :, :, None])[..., :3, 0]
    assert torch.allclose(mapped, kin.joints, atol=1e-12)
    # The root joint does not move under rotation alone.
    assert torch.allclose(kin.joints[:, 0], smpl_like.joints[0].expand(2, 3), atol=1e-12)


def test_blend_transforms_one_hot_is_bone(tiny):
    pose = random_pose(tiny.num_joints, batch=1, rng=np.random.default_rng(5))
    kin = forward_kinematics(pose, tiny.joints, tiny.parents)
    w = torch.eye(tiny.num_joints, dtype=torch.float64)[None]
    assert torch.allclose(blend_transforms(w, kin.A), kin.A, atol=1e-14)


def test_lbs_gradients_match_finite_differences(tiny):
    pose = random_pose(tiny.num_joints, batch=1, scale=0.5).requires_grad_(True)
    v = tiny.vertices[::20]
    w = tiny.weights[::20]

    def f(p):
        return skin_points(v, w, forward_kinematics(p, tiny.joints, tiny.parents).A)

    assert torch.autograd.gradcheck(f, (pose,), eps=1e-6, atol=1e-6)


def test_gradient_finite_at_zero_pose(tiny):
    pose = torch.zeros(1, tiny.num_joints, 3, dtype=torch.float64, requires_grad=True)
    out = skin_points(
        tiny.vertices, tiny.weights, forward_kinematics(pose, tiny.joints, tiny.parents).A
    )
    out.sum().backward()
    assert torch.isfinite(pose.grad).all()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0, allow_subnormal=False), min_size=3, max_size=3))
def test_axis_angle_round_trip(v):
    aa = torch.tensor(v, dtype=torch.float64)
    if aa.norm() > np.pi - 1e-6:  # keep inside the principal range, where the round trip is unique
        aa = aa / aa.norm() * (np.pi - 1e-3)
    R = axis_angle_to_matrix(aa)
    assert np.allclose(R.numpy(), Rotation.from_rotvec(aa.numpy()).as_matrix(), atol=1e-12)
    assert torch.allclose(matrix_to_axis_angle(R), aa, atol=1e-9)


def test_matrix_to_axis_angle_near_pi_and_identity():
    R = torch.from_numpy(Rotation.random(200, random_state=7).as_matrix())
    aa = matrix_to_axis_angle(R)
    assert torch.allclose(axis_angle_to_matrix(aa), R, atol=1e-10)
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))  # pi about x
    assert torch.allclose(axis_angle_to_matrix(matrix_to_axis_angle(flip)), flip, atol=1e-10)
    assert torch.allclose(
        matrix_to_axis_angle(torch.eye(3, dtype=torch.float64)), torch.zeros(3, dtype=torch.float64)
    )


def test_geodesic_and_rotation_between():
    a = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], dtype=torch.float64)
    b = torch.tensor([[0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0]], dtype=torch.float64)
    R = rotation_between(a, b)
    assert torch.allclose((R @ a[..., None])[..., 0], b, atol=1e-12)
    ang = geodesic_angle(torch.eye(3, dtype=torch.float64).expand(3, 3, 3), R)
    assert torch.allclose(
        ang, torch.tensor([np.pi / 2, np.pi, 0.0], dtype=torch.float64), atol=1e-9
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_follows_input(tiny, dtype):
    b = tiny.to(dtype=dtype)
    out = b.posed_vertices(random_pose(b.num_joints).to(dtype))
    assert out.dtype == dtype
