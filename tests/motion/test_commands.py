"""``fite motion`` end to end on tmp_path with a saved smpl-like body, and its error messages."""

from __future__ import annotations

import dataclasses

import pytest

from fite.cli import main
from fite.errors import DataError
from fite.motion.sequence import MotionSequence


@pytest.fixture
def body_npz(tmp_path, smpl_like):
    path = tmp_path / "body.npz"
    smpl_like.save(path)
    return path


def _err_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fite: error: ")
    return err[0]


def test_bvh(tmp_path, body_npz, smpl_like, shared_data, capsys):
    bvh = shared_data / "mocap" / "cmu_131_01.bvh"
    if not bvh.is_file():
        pytest.skip(f"{bvh} is absent")
    out = tmp_path / "m.npz"
    rc = main(["motion", str(bvh), "--body", str(body_npz), "--out", str(out), "--frames", "100:500:2"])
    assert rc == 0
    seq = MotionSequence.load(out, body=smpl_like)
    # 200 frames at 60 fps resampled to 30 fps: every other one.
    assert seq.num_frames == 100 and seq.fps == 30.0 and seq.name == "cmu_131_01"
    text = capsys.readouterr().out
    assert "frames   100 @ 30 fps" in text and smpl_like.hash in text and str(out) in text


def test_procedural(tmp_path, body_npz, smpl_like, capsys):
    out = tmp_path / "walk.npz"
    rc = main(["motion", "--procedural", "walk", "--seconds", "2", "--fps", "25",
               "--body", str(body_npz), "--out", str(out)])
    assert rc == 0
    seq = MotionSequence.load(out, body=smpl_like)
    assert seq.num_frames == 50 and seq.fps == 25.0
    assert "walk" in capsys.readouterr().out


def test_list(capsys):
    assert main(["motion", "--list"]) == 0
    text = capsys.readouterr().out
    for name in ("walk", "arm-swing", "squat", "torso-twist"):
        assert name in text


def test_errors(tmp_path, body_npz, capsys):
    out = str(tmp_path / "x.npz")
    assert main(["motion", str(tmp_path / "none.bvh"), "--body", str(body_npz), "--out", out]) == 2
    assert "none.bvh: BVH file not found" in _err_line(capsys)
    assert main(["motion", "--procedural", "moonwalk", "--body", str(body_npz), "--out", out]) == 2
    assert "'moonwalk' is unknown" in _err_line(capsys)
    assert main(["motion", "--procedural", "walk", "--body", str(tmp_path / "nobody.npz"), "--out", out]) == 2
    assert "nobody.npz: body file not found" in _err_line(capsys)
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\n0\n")
    assert main(["motion", str(bad), "--body", str(body_npz), "--out", out]) == 2
    assert "bad.bvh:5: found '}'; expected a number" in _err_line(capsys)
    assert main(["motion", "--procedural", "walk", "--frames", "1:2", "--out", out, "--body",
                 str(body_npz), "x.bvh"]) == 2
    assert "either a BVH file or --procedural" in _err_line(capsys)
    assert not (tmp_path / "x.npz").exists()


def test_body_without_joints(tmp_path, smpl_like, shared_data, capsys):
    bvh = shared_data / "mocap" / "cmu_01_01.bvh"
    if not bvh.is_file():
        pytest.skip(f"{bvh} is absent")
    odd = dataclasses.replace(smpl_like, joint_names=tuple(f"bone{i}" for i in range(24)), _hash=[])
    odd.save(tmp_path / "odd.npz")
    rc = main(["motion", str(bvh), "--body", str(tmp_path / "odd.npz"), "--out", str(tmp_path / "x.npz"),
               "--frames", "0:10"])
    assert rc == 2 and "no joint named 'pelvis'" in _err_line(capsys)


def test_wrong_body_for_sequence(tmp_path, body_npz, apose_body):
    out = tmp_path / "sq.npz"
    assert main(["motion", "--procedural", "squat", "--seconds", "1", "--body", str(body_npz),
                 "--out", str(out)]) == 0
    with pytest.raises(DataError, match=f"made for body .* not for this body {apose_body.hash}"):
        MotionSequence.load(out, body=apose_body)


def test_bad_frames(tmp_path, body_npz, shared_data, capsys):
    bvh = shared_data / "mocap" / "cmu_131_01.bvh"
    if not bvh.is_file():
        pytest.skip(f"{bvh} is absent")
    out = str(tmp_path / "x.npz")
    assert main(["motion", str(bvh), "--body", str(body_npz), "--out", out, "--frames", "a:b"]) == 2
    assert "--frames 'a:b'" in _err_line(capsys)
    assert main(["motion", str(bvh), "--body", str(body_npz), "--out", out, "--frames", "5000:"]) == 2
    assert "is empty" in _err_line(capsys)
