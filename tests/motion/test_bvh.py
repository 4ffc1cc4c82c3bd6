"""BVH reader: known angles and channel orders, End Sites, malformed files, the two CMU files."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fite.errors import DataError
from fite.motion.bvh import read_bvh

ATOL = 1e-12  # float64 Euler composition of exactly written angles

# Root: unusual channel order (positions interleaved, Y-X-Z rotations); child: a two-channel subset.
SMALL_BVH = """HIERARCHY
ROOT Base
{
  OFFSET 1.0 2.0 3.0
  CHANNELS 6 Zposition Yrotation Xposition Xrotation Yposition Zrotation
  JOINT Arm
  {
    OFFSET 0.0 2.0 0.0
    CHANNELS 2 Xrotation Zrotation
    End Site
    {
      OFFSET 0.0 1.5 0.0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.0333333
0 0 0 0 0 0 0 0
5 30 -1 45 2 60 90 -20
-7 -10 4 0 0.5 180 0 33
"""

MB_NAMES = (
    "Hips LHipJoint LeftUpLeg LeftLeg LeftFoot LeftToeBase RHipJoint RightUpLeg RightLeg RightFoot "
    "RightToeBase LowerBack Spine Spine1 Neck Neck1 Head LeftShoulder LeftArm LeftForeArm LeftHand "
    "LeftFingerBase LFingers LThumb RightShoulder RightArm RightForeArm RightHand RightFingerBase "
    "RFingers RThumb").split()
MAX_NAMES = (
    "Hips LHipJoint LeftHip LeftKnee LeftAnkle LeftToe RHipJoint RightHip RightKnee RightAnkle RightToe "
    "lowerback Chest Chest2 lowerneck Neck Head LeftCollar LeftShoulder LeftElbow LeftWrist lhand "
    "LFingers LThumb RightCollar RightShoulder RightElbow RightWrist rhand RFingers RThumb").split()


def _rx(d):
    c, s = math.cos(math.radians(d)), math.sin(math.radians(d))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(d):
    c, s = math.cos(math.radians(d)), math.sin(math.radians(d))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(d):
    c, s = math.cos(math.radians(d)), math.sin(math.radians(d))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@pytest.fixture
def small(tmp_path):
    path = tmp_path / "small.bvh"
    path.write_text(SMALL_BVH)
    return read_bvh(path)


def test_small_hierarchy(small):
    assert small.names == ("Base", "Arm")
    assert small.parents.tolist() == [-1, 0]
    np.testing.assert_array_equal(small.offsets, [[1, 2, 3], [0, 2, 0]])
    assert small.channels[1] == ("Xrotation", "Zrotation")
    assert small.end_site_parents.tolist() == [1]
    np.testing.assert_array_equal(small.end_site_offsets, [[0, 1.5, 0]])
    assert small.num_frames == 3 and small.rotations.shape == (3, 2, 3, 3)
    assert small.translations.shape == (3, 2, 3) and small.fps == pytest.approx(30.0, rel=1e-5)


def test_small_known_angles(small):
    # Frame 1: Zpos 5, Yrot 30, Xpos -1, Xrot 45, Ypos 2, Zrot 60 | Arm Xrot 90, Zrot -20.
    np.testing.assert_allclose(small.rotations[1, 0], _ry(30) @ _rx(45) @ _rz(60), atol=ATOL)
    np.testing.assert_allclose(small.rotations[1, 1], _rx(90) @ _rz(-20), atol=ATOL)
    np.testing.assert_allclose(small.root_positions[1], [-1, 2, 5], atol=ATOL)
    np.testing.assert_allclose(small.rotations[2, 0], _ry(-10) @ _rx(0) @ _rz(180), atol=ATOL)
    np.testing.assert_allclose(small.rotations[2, 1], _rx(0) @ _rz(33), atol=ATOL)
    np.testing.assert_allclose(small.root_positions[2], [4, 0.5, -7], atol=ATOL)
    np.testing.assert_allclose(small.rotations[0], np.broadcast_to(np.eye(3), (2, 3, 3)), atol=ATOL)
    W, x = small.world()
    np.testing.assert_allclose(W[1, 1], small.rotations[1, 0] @ small.rotations[1, 1], atol=ATOL)
    np.testing.assert_allclose(x[1, 1], [-1, 2, 5] + small.rotations[1, 0] @ [0, 2, 0], atol=ATOL)
    np.testing.assert_allclose(small.rest_positions(), [[1, 2, 3], [1, 4, 3]])


def test_select_frames(small):
    sub = small.select(slice(0, None, 2))
    assert sub.num_frames == 2 and sub.frame_time == pytest.approx(2 * small.frame_time)
    np.testing.assert_array_equal(sub.rotations[1], small.rotations[2])
    with pytest.raises(DataError, match="empty"):
        small.select(slice(5, 9))


@pytest.mark.parametrize("bad, match", [
    (lambda s: s.replace("  OFFSET 0.0 2.0 0.0", "  OFFSET 0.0 two 0.0"), r"small\.bvh:8: .*'two'"),
    (lambda s: s.replace("CHANNELS 2 Xrotation Zrotation", "CHANNELS 2 Xrotation Wrotation"),
     r"small\.bvh:9: .*Wrotation"),
    (lambda s: s.replace("-7 -10 4 0 0.5 180 0 33", "-7 -10 4 0 0.5 180 0"), r"small\.bvh:21: frame 2 has 7"),
    (lambda s: s.replace("5 30 -1 45 2 60 90 -20", "5 30 -1 45 2 x 90 -20"), r"small\.bvh:20: frame 1"),
    (lambda s: s.replace("MOTION", "MOTON"), r"small\.bvh: no 'MOTION'"),
    (lambda s: s.replace("Frames: 3", "Frames: 4"), r"small\.bvh:17: field 'Frames' is '4'; .* 1 to 3"),
    (lambda s: s.replace("Frame Time: 0.0333333", "Frame Tim 0.03"), r"small\.bvh:18: .*Frame Time"),
    (lambda s: s.replace("JOINT Arm", "JOINT Base"), r"small\.bvh: joint name\(s\) Base"),
    (lambda s: s.replace("    End Site", "    End Sight"), r"small\.bvh:10: found 'Sight'"),
    (lambda s: s.replace("}\nMOTION", "MOTION"), r"small\.bvh:.*file ends early"),
])
def test_malformed(tmp_path, bad, match):
    path = tmp_path / "small.bvh"
    path.write_text(bad(SMALL_BVH))
    with pytest.raises(DataError, match=match):
        read_bvh(path)


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match="nothere.bvh: cannot read"):
        read_bvh(tmp_path / "nothere.bvh")


def test_cmu_motionbuilder(cmu_mb):
    assert cmu_mb.num_frames == 2752 and cmu_mb.fps == 120.0
    assert list(cmu_mb.names) == MB_NAMES
    assert cmu_mb.rotations.shape == (2752, 31, 3, 3)
    assert all(c == ("Zrotation", "Yrotation", "Xrotation") for c in cmu_mb.channels[1:])
    # First frame line: root 9.3722 17.8693 -17.3198, rotations 0; LeftUpLeg Zrotation -17.
    np.testing.assert_allclose(cmu_mb.root_positions[0], [9.3722, 17.8693, -17.3198])
    np.testing.assert_allclose(cmu_mb.rotations[0, 2], _rz(-17), atol=ATOL)
    np.testing.assert_allclose(cmu_mb.rotations[0, 0], np.eye(3), atol=ATOL)
    assert len(cmu_mb.end_site_parents) == 7
    rot = cmu_mb.rotations
    assert np.allclose(rot @ np.swapaxes(rot, -1, -2), np.eye(3), atol=1e-9)


def test_cmu_3dsmax(cmu_max):
    assert cmu_max.num_frames == 994 and cmu_max.fps == 120.0
    assert list(cmu_max.names) == MAX_NAMES
    # The arm chain uses another Euler order than the rest of the file.
    assert cmu_max.channels[MAX_NAMES.index("LeftShoulder")] == ("Zrotation", "Xrotation", "Yrotation")
    assert cmu_max.channels[MAX_NAMES.index("Chest")] == ("Zrotation", "Yrotation", "Xrotation")
    # Frame 0: root 5.2300 16.9002 -33.8986, then Z Y X = -5.4029 9.8098 10.4956.
    np.testing.assert_allclose(cmu_max.root_positions[0], [5.23, 16.9002, -33.8986])
    np.testing.assert_allclose(cmu_max.rotations[0, 0], _rz(-5.4029) @ _ry(9.8098) @ _rx(10.4956), atol=ATOL)
