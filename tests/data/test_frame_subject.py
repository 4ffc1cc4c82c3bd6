"""Scan frame files, the lazy Subject, and surface sampling."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from fite.data import ScanFrame, Subject, read_frame, write_frame
from fite.errors import DataError, MeshError
from fite.geometry.sampling import sample_surface


def test_frame_round_trip_and_flat_pose(tmp_path):
    f = ScanFrame(pose=np.arange(18.0).reshape(6, 3), transl=np.ones(3),
                  scan_pc=np.zeros((5, 3)), scan_n=np.tile([0, 0, 1.0], (5, 1)))
    write_frame(tmp_path / "a.npz", f)
    back = read_frame(tmp_path / "a.npz", needs=("pose", "scan_pc"))
    assert back.name == "a" and back.pose.shape == (6, 3) and back.scan_pc.dtype == np.float32
    assert back.scan_v is None and back.has_points and not back.has_mesh
    np.savez(tmp_path / "flat.npz", pose=np.arange(18.0), transl=np.zeros(3))
    assert read_frame(tmp_path / "flat.npz").pose.shape == (6, 3)


def test_read_frame_errors(tmp_path):
    np.savez(tmp_path / "a.npz", pose=np.zeros((6, 3)), transl=np.zeros(3))
    with pytest.raises(DataError, match=r"a\.npz: missing field\(s\) scan_v"):
        read_frame(tmp_path / "a.npz", needs=("pose", "transl", "scan_v"))
    np.savez(tmp_path / "b.npz", pose=np.zeros((6, 2)), transl=np.zeros(3))
    with pytest.raises(DataError, match="'pose' has shape"):
        read_frame(tmp_path / "b.npz")


def test_subject_lists_frames_lazily(tmp_path, tiny):
    root = tmp_path / "s"
    tiny.save(root / "body.npz")
    for i in (2, 0, 1):
        write_frame(root / "train" / f"{i:04d}.npz", ScanFrame(pose=np.zeros((6, 3)), transl=np.full(3, i)))
    s = Subject(root)
    assert [p.stem for p in s.frame_paths("train")] == ["0000", "0001", "0002"]
    assert s.frame_paths("test") == [] and s.splits() == ["train"]
    assert s.read("train", 2).transl[0] == 2 and s.read("train", "0001").transl[0] == 1
    assert s.body.hash == tiny.hash
    with pytest.raises(DataError, match="out of range"):
        s.read("train", 5)
    with pytest.raises(DataError, match="unknown split"):
        s.frame_paths("val")
    s.write_info({"split": "interpolation"})
    assert s.info == {"split": "interpolation"}


def test_sampling_is_area_uniform_and_seeded():
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    a = sample_surface(box.vertices, box.faces, 60000, rng=3)
    b = sample_surface(box.vertices, box.faces, 60000, rng=3)
    assert np.array_equal(a.points, b.points)
    # Fraction of points on the two 2x3 faces (x = ±0.5) equals their share of the area: 12 / 22.
    on_x = np.isclose(np.abs(a.points[:, 0]), 0.5)
    assert abs(on_x.mean() - 12 / 22) < 0.01
    # Normals are the outward face normals.
    assert np.allclose(a.normals[on_x, 0], np.sign(a.points[on_x, 0]))
    assert np.allclose(np.linalg.norm(a.normals, axis=1), 1)


def test_sampling_points_lie_on_faces():
    s = trimesh.creation.icosphere(subdivisions=2)
    out = sample_surface(s.vertices, s.faces, 1000, rng=0)
    rebuilt = (out.bary[:, :, None] * s.vertices[s.faces[out.face_idx]]).sum(1)
    assert np.allclose(rebuilt, out.points) and np.allclose(out.bary.sum(1), 1)


def test_sampling_zero_area_mesh():
    with pytest.raises(MeshError, match="zero area"):
        sample_surface(np.zeros((3, 3)), np.array([[0, 1, 2]]), 10)
