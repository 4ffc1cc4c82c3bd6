"""`fite check`: each bad-input case is reported with its message, exit code 2, no traceback."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from fite.cli import main
from fite.data import ScanFrame, write_frame
from fite.data.check import check_subject
from fite.geometry.sampling import sample_surface


def _scan(body, pose, num_points=500, seed=0):
    v = body.posed_vertices(pose).numpy()
    f = body.faces.numpy()
    s = sample_surface(v, f, num_points, rng=seed)
    return ScanFrame(pose=pose.numpy(), transl=np.zeros(3), scan_v=v, scan_f=f,
                     scan_pc=s.points, scan_n=s.normals)


@pytest.fixture
def subject(tmp_path, tiny):
    root = tmp_path / "subj"
    tiny.save(root / "body.npz")
    for i in range(3):
        write_frame(root / "train" / f"{i:04d}.npz", _scan(tiny, tiny.zero_pose(), seed=i))
    write_frame(root / "test" / "0000.npz", _scan(tiny, tiny.zero_pose()).without_scan())
    return root


def _edit(path, **changes):
    z = dict(np.load(path))
    for k, v in changes.items():
        if v is None:
            z.pop(k)
        else:
            z[k] = v
    np.savez(path, **z)


def test_clean_subject_is_ok(subject, capsys):
    report = check_subject(subject)
    assert report.ok, report.problems
    assert report.frames == {"train": 3, "test": 1} and report.closed_meshes == 3
    assert main(["check", str(subject)]) == 0
    assert "status   OK" in capsys.readouterr().out


def test_extrapolation_split_is_checked_as_a_test_split(subject):
    import shutil

    (subject / "extrapolation").mkdir()
    test_frame = sorted((subject / "test").glob("*.npz"))[0]
    shutil.copyfile(test_frame, subject / "extrapolation" / "00000.npz")
    report = check_subject(subject)
    assert report.ok and report.frames["extrapolation"] == 1
    _edit(subject / "extrapolation" / "00000.npz", pose=None)
    report = check_subject(subject)
    assert not report.ok and any("extrapolation" in p.path and "pose" in p.message for p in report.problems)


CASES = [
    ({"scan_n": None}, "missing field(s) scan_n; train frames need"),
    ({"scan_v": np.zeros((10, 2))}, "field 'scan_v' has shape (10, 2); expected (N, 3)"),
    ({"scan_f": np.zeros((4, 3), dtype=np.float32)}, "field 'scan_f' has dtype float32; expected int"),
    ({"pose": np.zeros((5, 3))}, "field 'pose' has 5 joints; expected 6"),
    ({"pose": np.full((6, 3), np.nan)}, "field 'pose' contains NaN or Inf"),
    ({"transl": np.zeros(2)}, "field 'transl' has shape (2,); expected (3,)"),
    ({"scan_pc": np.full((500, 3), np.inf)}, "field 'scan_pc' contains NaN or Inf"),
    ({"scan_n": np.full((500, 3), 0.5)}, "field 'scan_n' has 500 non-unit normals"),
    ({"scan_n": np.tile([0, 0, 1.0], (499, 1))}, "field 'scan_n' has 499 rows; expected 500"),
]


@pytest.mark.parametrize("changes, message", CASES)
def test_bad_field_is_reported(subject, changes, message, capsys):
    _edit(subject / "train" / "0001.npz", **changes)
    report = check_subject(subject)
    assert any(message in str(p) for p in report.problems), [str(p) for p in report.problems]
    assert any("0001.npz" in p.path for p in report.problems)
    assert main(["check", str(subject)]) == 2
    out = capsys.readouterr()
    assert message in out.out and "Traceback" not in out.out + out.err


def test_open_mesh_reports_boundary_edges(subject):
    path = subject / "train" / "0002.npz"
    f = np.load(path)["scan_f"]
    _edit(path, scan_f=f[:-4])
    problems = [str(p) for p in check_subject(subject).problems]
    assert any("is an open mesh" in p and "boundary edges" in p for p in problems), problems
    # An open mesh is fine where stage 1 is not needed.
    assert check_subject(subject, needs="avatar").ok


def test_truncated_and_corrupt_files(subject, capsys):
    path = subject / "train" / "0000.npz"
    path.write_bytes(path.read_bytes()[:200])
    (subject / "train" / "0003.npz").write_text("not a zip")
    problems = [str(p) for p in check_subject(subject).problems]
    assert sum("not a readable npz" in p for p in problems) == 2, problems
    assert main(["check", str(subject)]) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_point_counts_differ_offers_resampling_which_fixes_it(subject, tiny, capsys):
    write_frame(subject / "train" / "0001.npz", _scan(tiny, tiny.zero_pose(), num_points=300))
    problems = [str(p) for p in check_subject(subject).problems]
    assert any("point counts differ across frames: 300 (1 frames), 500 (2 frames)" in p
               and "--resample-points 500" in p for p in problems), problems
    assert main(["check", str(subject), "--resample-points", "400"]) == 0
    out = capsys.readouterr().out
    assert "resampled 3 frames" in out and "400 points x 3 frames" in out


def test_missing_body_and_empty_train(tmp_path):
    root = tmp_path / "empty"
    root.mkdir()
    problems = [str(p) for p in check_subject(root).problems]
    assert any("body.npz: file not found" in p for p in problems)
    assert any("no frames; the train split needs" in p for p in problems)


def test_joint_count_checked_against_body(subject):
    # A scan mesh of another body is fine, but the pose must match the body's joints.
    _edit(subject / "test" / "0000.npz", pose=np.zeros(7 * 3))
    problems = [str(p) for p in check_subject(subject).problems]
    assert any("test/0000.npz: field 'pose' has 7 joints; expected 6" in p for p in problems)


def test_test_frames_with_scans_are_validated(subject):
    box = trimesh.creation.box()
    _edit(subject / "test" / "0000.npz", scan_v=box.vertices, scan_f=box.faces[:-1])
    problems = [str(p) for p in check_subject(subject, needs="evaluate").problems]
    assert any("test/0000.npz" in p and "open mesh" in p for p in problems), problems
