"""Raw scans for body fitting: frame detection (up axis, units), point clouds with and without normals,
and ``fite import scans --fit-body`` end to end on millimetre, Z-up scans of a known body."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from fite.cli import main
from fite.data.importers.raw_scans import (
    SHEET_FILE,
    RawScan,
    detect_frame,
    isolated_points,
    read_raw_scan,
    to_fit_scan,
)
from fite.errors import DataError

Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # y-up (x, y, z) -> z-up (x, -z, y)


def _person(height: float, n: int = 500, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = rng.uniform(-0.2, 0.2, (n, 3))
    p[:, 1] = rng.uniform(0.0, height, n)
    return p


def test_detect_frame_finds_up_axis_and_units():
    scans = [RawScan(f"{i}", __import__("pathlib").Path(f"s/{i}.ply"), 1000.0 * _person(1.7, seed=i) @ Z_UP.T,
                     None, None) for i in range(3)]
    R, scale, info = detect_frame(scans)
    assert info["up"] == "z" and info["units"] == "mm" and scale == 1e-3
    back = scale * scans[0].vertices @ R.T
    assert np.ptp(back[:, 1]) == pytest.approx(np.ptp(_person(1.7, seed=0)[:, 1]), rel=1e-9)
    assert info["scan_height_m"] == pytest.approx(1.7, abs=0.05)
    R2, s2, info2 = detect_frame(scans, up="z", units="mm")
    assert np.allclose(R2, R) and s2 == scale and info2["units_from"] == "given"


def test_detect_frame_refuses_sizes_of_no_person():
    from pathlib import Path

    scans = [RawScan("a", Path("scans/a.ply"), _person(6.0), None, None)]
    with pytest.raises(DataError, match=r"scans: the scans span 5\.9\d* units along y"):
        detect_frame(scans)
    with pytest.raises(DataError, match="expected 0.5"):
        detect_frame([RawScan("a", Path("scans/a.ply"), _person(1.7), None, None)], units="mm")


def _sphere(n: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return 0.8 * d + np.array([0.0, 0.9, 0.0]), d


def test_point_clouds_with_and_without_normals(tmp_path):
    import trimesh

    from fite.avatar.io import write_points_ply

    x, n = _sphere()
    write_points_ply(tmp_path / "with.ply", x.astype(np.float32), n.astype(np.float32))
    trimesh.PointCloud(x).export(tmp_path / "without.ply")
    a, b = read_raw_scan(tmp_path / "with.ply"), read_raw_scan(tmp_path / "without.ply")
    assert a.faces is None and a.normals is not None and np.allclose(a.normals, n, atol=1e-6)
    assert b.faces is None and b.normals is None
    rng = np.random.default_rng(0)
    for scan in (a, b):
        fs = to_fit_scan(scan, np.eye(3), 1.0, rng=rng)
        radial = fs.points - np.array([0.0, 0.9, 0.0])
        radial /= np.linalg.norm(radial, axis=1, keepdims=True)
        cos = (fs.normals * radial).sum(1)
        assert (cos > 0.9).mean() > 0.95  # outward, whether read or estimated (PCA) and turned outward


def test_unusable_scan_is_one_line_error(tmp_path, capsys):
    import trimesh

    (tmp_path / "scans").mkdir()
    trimesh.PointCloud(np.random.default_rng(0).normal(size=(20, 3))).export(tmp_path / "scans" / "000.ply")
    code = main(["import", "scans", str(tmp_path / "scans"), "--fit-body", "--out", str(tmp_path / "out"),
                 "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err[-1].startswith("fite: error: ") and "000.ply: 20 points" in err[-1]


def test_import_scans_fit_body_end_to_end(tmp_path):
    """Three millimetre, Z-up scans of the test body in known poses, turned and moved (one scanner frame):
    the subject folder holds the fitted poses, which put the body back onto each scan."""
    import trimesh

    from fite.body import axis_angle_to_matrix
    from fite.testing import dense_body, procedural_poses, smpl_like_body

    body = dense_body(smpl_like_body())
    body.save(tmp_path / "body.npz")
    pose = procedural_poses(body, 3, seed=5)
    verts = body.posed_vertices(pose).numpy()
    src = tmp_path / "raw"
    src.mkdir()
    rng = np.random.default_rng(3)
    R = axis_angle_to_matrix(torch.tensor([0.0, rng.uniform(0, 2 * math.pi), 0.0], dtype=torch.float64)).numpy()
    t = rng.uniform(-1, 1, 3)  # one scanner frame for the sequence
    for i, v in enumerate(verts):
        world = (v @ R.T + t) @ Z_UP.T * 1000.0
        trimesh.Trimesh(world, body.faces.numpy(), process=False).export(src / f"{i:03d}.ply")
    out = tmp_path / "subject"
    code = main(["import", "scans", str(src), "--fit-body", "--body", str(tmp_path / "body.npz"), "--out", str(out),
                 "--num-points", "3000", "--fit-iterations", "120", "--no-progress"])
    assert code == 0
    info = json.loads((out / "subject.json").read_text())
    fit = info["body_fit"]
    assert fit["up"] == "z" and fit["units"] == "mm" and fit["up_from"] == fit["units_from"] == "detected"
    assert fit["fit_seconds"] > 0
    assert (out / SHEET_FILE).is_file()
    records = info["frames"]
    assert sorted(records) == ["000", "001", "002"]
    # the importer's own check: the posed fitted body against the written (metre, Y-up) scan
    assert max(r["body_to_scan_mm"] for r in records.values()) < 25.0, records
    assert all(r["fit_scan_to_body_mm"] < 25.0 for r in records.values())


def test_isolated_points_are_the_strays_off_a_surface():
    rng = np.random.default_rng(3)
    d = rng.normal(size=(6000, 3))
    surface = 0.5 * d / np.linalg.norm(d, axis=1, keepdims=True)  # a 0.5 m sphere, uniform
    stray = rng.uniform(-0.6, 0.6, (400, 3))
    r = np.linalg.norm(stray, axis=1)
    stray = stray[np.abs(r - 0.5) > 0.1][:60]  # 1% of the points, at least 10 cm off the surface
    flagged = isolated_points(np.concatenate([surface, stray]))
    assert flagged[len(surface):].all()
    assert flagged[:len(surface)].mean() < 0.002
    cloud = RawScan("s", __import__("pathlib").Path("s.ply"), np.concatenate([surface, stray]), None, None)
    fit = to_fit_scan(cloud, np.eye(3), 1.0, rng=np.random.default_rng(0))
    assert len(fit.points) >= 0.998 * len(surface) and np.abs(np.linalg.norm(fit.points, axis=1) - 0.5).max() < 0.1
