"""SkinnedBody: canonical pose, file round trip, hash, and validation messages."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from fite._util.io import load_npz, save_npz
from fite.body import SkinnedBody, axis_angle_to_matrix, geodesic_angle
from fite.errors import BodyModelError, DataError, ShapeError


def test_canonical_pose_spreads_hips(smpl_like):
    cp = smpl_like.canonical_pose(15.0)
    l, r = smpl_like.joint_index("left_hip"), smpl_like.joint_index("right_hip")
    assert torch.allclose(cp[l], torch.tensor([0, 0, math.radians(15)], dtype=torch.float64))
    assert torch.allclose(cp[r], torch.tensor([0, 0, -math.radians(15)], dtype=torch.float64))
    others = [j for j in range(24) if j not in (l, r)]
    assert torch.equal(cp[others], smpl_like.tpose[others])
    # Left foot moves to +X (outwards), right foot to -X.
    kin = smpl_like.kinematics(cp)
    ank_l, ank_r = smpl_like.joint_index("left_ankle"), smpl_like.joint_index("right_ankle")
    assert kin.joints[0, ank_l, 0] > smpl_like.joints[ank_l, 0] + 0.05
    assert kin.joints[0, ank_r, 0] < smpl_like.joints[ank_r, 0] - 0.05


def test_canonical_pose_composes_on_tpose_hips(smpl_like):
    tpose = smpl_like.tpose.clone()
    tpose[1] = torch.tensor([0.2, -0.1, 0.05], dtype=torch.float64)
    body = dataclasses.replace(smpl_like, tpose=tpose, _hash=[])
    cp = body.canonical_pose(15.0)
    R_expected = axis_angle_to_matrix(
        torch.tensor([0, 0, math.radians(15)], dtype=torch.float64)
    ) @ axis_angle_to_matrix(tpose[1])
    assert geodesic_angle(axis_angle_to_matrix(cp[1]), R_expected) < 1e-9


def test_save_load_round_trip(tmp_path, tiny):
    path = tmp_path / "body.npz"
    tiny.save(path)
    back = SkinnedBody.load(path)
    assert back.hash == tiny.hash
    assert back.joint_names == tiny.joint_names
    for f in ("vertices", "faces", "weights", "joints", "parents", "tpose"):
        assert torch.equal(getattr(back, f), getattr(tiny, f)), f
    assert back.source_info == tiny.source_info


def test_hash_changes_with_content(tiny):
    moved = dataclasses.replace(tiny, vertices=tiny.vertices + 1e-3, _hash=[])
    assert moved.hash != tiny.hash


def _tamper(tmp_path, tiny, **changes):
    path = tmp_path / "body.npz"
    tiny.save(path)
    z = load_npz(path)
    for k, v in changes.items():
        if v is None:
            z.pop(k)
        else:
            z[k] = v
    z.pop("body_hash", None) if "keep_hash" not in changes else None
    save_npz(path, z)
    return path


@pytest.mark.parametrize(
    "changes, error, match",
    [
        ({"weights": None}, BodyModelError, "missing field.*weights"),
        ({"weights": np.ones((10, 6))}, BodyModelError, "'weights' has shape"),
        ({"joints": np.ones((6, 2))}, BodyModelError, "'joints' has shape"),
        ({"parents": np.array([-1, 0, 0, 0, 1, 7])}, BodyModelError, "'parents'"),
        ({"joint_names": np.array(["a"] * 6)}, BodyModelError, "duplicates"),
    ],
)
def test_load_rejects_bad_fields(tmp_path, tiny, changes, error, match):
    path = _tamper(tmp_path, tiny, **changes)
    with pytest.raises(error, match=match) as e:
        SkinnedBody.load(path)
    assert str(path) in str(e.value)


def test_load_rejects_unnormalised_weights_and_nan(tmp_path, tiny):
    w = tiny.weights.numpy().copy()
    w[3] *= 2
    with pytest.raises(BodyModelError, match="rows must sum to 1"):
        SkinnedBody.load(_tamper(tmp_path, tiny, weights=w))
    v = tiny.vertices.numpy().copy()
    v[0, 0] = np.nan
    with pytest.raises(BodyModelError, match="NaN"):
        SkinnedBody.load(_tamper(tmp_path, tiny, vertices=v))


def test_load_detects_altered_file(tmp_path, tiny):
    path = tmp_path / "body.npz"
    tiny.save(path)
    z = load_npz(path)
    z["vertices"] = z["vertices"] + 0.01
    save_npz(path, z)
    with pytest.raises(BodyModelError, match="altered"):
        SkinnedBody.load(path)


def test_load_missing_and_corrupt_files(tmp_path):
    with pytest.raises(DataError, match="file not found"):
        SkinnedBody.load(tmp_path / "nope.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 definitely not a zip")
    with pytest.raises(DataError, match="not a readable npz"):
        SkinnedBody.load(bad)


def test_validate_shape_error_names_field(tiny):
    broken = dataclasses.replace(tiny, faces=tiny.faces[:, :2], _hash=[])
    with pytest.raises(ShapeError, match="'faces' has shape"):
        broken.validate()


def test_unknown_joint_name(tiny):
    with pytest.raises(BodyModelError, match="no joint named 'tail'"):
        tiny.joint_index("tail")
