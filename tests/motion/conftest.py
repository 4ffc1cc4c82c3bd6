"""Fixtures for the motion tests: an A-pose variant of the smpl-like body and the CMU BVH files."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from fite.body.skinned_body import SkinnedBody
from fite.motion.bvh import read_bvh

APOSE_DEG = 45.0  # arms lowered from the T-pose in the A-pose test body


def make_apose_body(tbody: SkinnedBody, deg: float = APOSE_DEG) -> SkinnedBody:
    """Rebuild ``tbody`` (T-pose rest) so that it rests with the arms lowered by ``deg``."""
    pose = tbody.zero_pose()
    a = math.radians(deg)
    pose[tbody.joint_index("left_shoulder")] = torch.tensor([0.0, 0.0, -a], dtype=pose.dtype)
    pose[tbody.joint_index("right_shoulder")] = torch.tensor([0.0, 0.0, a], dtype=pose.dtype)
    v = tbody.posed_vertices(pose)
    joints = tbody.kinematics(pose).joints[0]
    # From the new rest back to the T-pose: the inverse shoulder turns, children stay world-aligned.
    return dataclasses.replace(tbody, vertices=v, joints=joints, tpose=-pose, source='{"model": "apose"}',
                               _hash=[]).validate()


@pytest.fixture(scope="session")
def apose_body(smpl_like) -> SkinnedBody:
    return make_apose_body(smpl_like)


@pytest.fixture(scope="session")
def cmu_mb(shared_data):
    path = shared_data / "mocap" / "cmu_01_01.bvh"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    return read_bvh(path)


@pytest.fixture(scope="session")
def cmu_max(shared_data):
    path = shared_data / "mocap" / "cmu_131_01.bvh"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    return read_bvh(path)
