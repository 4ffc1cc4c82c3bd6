"""`fite synth` end to end on tiny settings: frames, splits, resume, ground truth, check."""

from __future__ import annotations

import argparse
import json
from types import SimpleNamespace

import numpy as np
import pytest

from fite import cli
from fite._util.io import load_npz
from fite.data.check import check_subject
from fite.errors import ConfigError
from fite.geometry.mesh import boundary_edge_count, face_component_count
from fite.motion.procedural import procedural_motion
from fite.synth import commands
from fite.synth.generate import _jobs, pick_frames

TINY = ["--poisson-depth", "6", "--points", "2000", "--views", "12", "--pixel-mm", "9", "--no-progress",
        "--procedural", "walk", "--seconds", "1", "--fps", "10"]


def _run(*argv: str) -> int:
    p = argparse.ArgumentParser(parents=[cli._common_parser()])
    commands.add_arguments(p)
    return commands.run(p.parse_args(list(argv)))


def test_pick_frames_even_and_all():
    assert pick_frames(10, None).tolist() == list(range(10))
    assert pick_frames(10, 20).tolist() == list(range(10))
    assert pick_frames(9, 3).tolist() == [0, 4, 8]
    with pytest.raises(ConfigError, match="--frames"):
        pick_frames(9, 0)


def test_jobs_split_interpolation_and_extrapolation():
    seq, other = SimpleNamespace(num_frames=12), SimpleNamespace(num_frames=30)
    jobs = _jobs(seq, None, "interpolation", 3, 6, None)
    assert [j[0] for j in jobs] == ["train", "test", "test"] * 2  # every 3rd of the 6 chosen frames trains
    assert [j[2] for j in jobs] == pick_frames(12, 6).tolist()
    ext = _jobs(seq, other, "extrapolation", 2, 4, 5)
    assert [j[0] for j in ext].count("train") == 4 and [j[0] for j in ext].count("test") == 5
    assert all(j[3] for j in ext if j[0] == "test")  # test frames come from the test motion
    with pytest.raises(ConfigError, match="test-motion"):
        _jobs(seq, None, "extrapolation", 2, 4, None)
    with pytest.raises(ConfigError, match="every"):
        _jobs(seq, None, "interpolation", 1, 4, None)


def test_test_keep_scans_the_frames_the_evaluation_measures():
    """``test_keep`` drops test frames but never a training frame, and keeps exactly the frames that
    ``fite evaluate --frames N`` picks (spaced_frames: evenly spaced, first and last)."""
    from fite.avatar.animate import spaced_frames

    seq, other = SimpleNamespace(num_frames=120), SimpleNamespace(num_frames=60)
    full = _jobs(seq, other, "interpolation", 2, 20, 4)
    kept = _jobs(seq, other, "interpolation", 2, 20, 4, test_keep=2)
    assert [j for j in kept if j[0] == "train"] == [j for j in full if j[0] == "train"]
    for split in ("test", "extrapolation"):
        all_tests = [j for j in full if j[0] == split]
        assert [j for j in kept if j[0] == split] == spaced_frames(all_tests, 2)
        assert len(spaced_frames(all_tests, 2)) == 2
    ext = _jobs(seq, other, "extrapolation", 2, 6, 5, test_keep=3)
    assert [j[2] for j in ext if j[0] == "test"] == [j[2] for j in spaced_frames(
        [j for j in _jobs(seq, other, "extrapolation", 2, 6, 5) if j[0] == "test"], 3)]
    assert _jobs(seq, other, "interpolation", 2, 20, 4, test_keep=50) == full
    with pytest.raises(ConfigError, match="test-keep"):
        _jobs(seq, other, "interpolation", 2, 20, 4, test_keep=0)


@pytest.mark.slow
def test_synth_end_to_end_resume_and_check(tmp_path, anny_build, capsys):
    out = tmp_path / "skirt_subject"
    args = ("--out", str(out), "--outfit", "skirt", "--frames", "3", "--calibration", "--workers", "1", *TINY)
    assert _run(*args) == 0
    info = json.loads((out / "subject.json").read_text())
    split = info["settings"]["split"]
    assert split["kind"] == "interpolation" and split["every"] == 2
    assert split["train"] == ["00000", "00009", "calibration_00"] and split["test"] == ["00004"]
    assert set(info["quality"]) == {"train/00000", "train/00009", "train/calibration_00", "test/00004"}
    report = check_subject(out)
    assert report.ok, [str(p) for p in report.problems]
    assert report.frames == {"train": 3, "test": 1}
    calib = load_npz(out / "train" / "calibration_00.npz")
    a_pose = procedural_motion("a-pose", anny_build.body, seconds=0.1, fps=10)
    assert np.allclose(calib["pose"], a_pose.poses[0].numpy())
    for split_name, name in (("train", "00000"), ("test", "00004")):
        z = load_npz(out / split_name / f"{name}.npz")
        assert {"pose", "transl", "scan_v", "scan_f", "scan_pc", "scan_n"} <= set(z)
        assert boundary_edge_count(z["scan_f"]) == 0 and face_component_count(len(z["scan_v"]), z["scan_f"]) == 1
    gt = load_npz(out / "fite" / "gt_canonical.npz")
    assert np.allclose(gt["pose"], anny_build.body.canonical_pose(15.0).numpy())
    assert list(gt["garment_names"]) == ["tights-torso", "skirt"] and "garment1_v" in gt
    assert (out / "preview.png").stat().st_size > 1000
    capsys.readouterr()
    # Resume: nothing is redone.
    mtime = (out / "train" / "00000.npz").stat().st_mtime_ns
    assert _run(*args) == 0
    assert (out / "train" / "00000.npz").stat().st_mtime_ns == mtime
    # Other settings need --fresh.
    with pytest.raises(ConfigError, match="--fresh"):
        _run("--out", str(out), "--outfit", "tights", "--frames", "3", "--workers", "1", *TINY)
    # --fresh redoes fite's files and leaves the user's.
    (out / "train" / "mine.npz").write_bytes(b"user")
    (out / "notes.txt").write_text("user")
    assert _run(*args, "--fresh") == 0
    assert (out / "train" / "00000.npz").stat().st_mtime_ns != mtime
    assert (out / "train" / "mine.npz").read_bytes() == b"user" and (out / "notes.txt").read_text() == "user"


def test_synth_refuses_a_folder_it_did_not_make(tmp_path, capsys):
    mine = tmp_path / "mine"
    (mine / "train").mkdir(parents=True)
    (mine / "train" / "mine.npz").write_bytes(b"user")
    for extra in ((), ("--fresh",)):
        assert cli.main(["synth", "--out", str(mine), "--outfit", "tights", "--frames", "2", "--workers", "1",
                         *TINY, *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "fite did not write" in err[0], err
    assert [p.relative_to(mine).as_posix() for p in mine.rglob("*")] == ["train", "train/mine.npz"]


@pytest.mark.slow
def test_synth_workers_and_extrapolation(tmp_path):
    from fite.geometry.poisson import PoissonSettings
    from fite.synth import generate_subject
    from fite.synth.scanner import ScannerSettings

    scanner = ScannerSettings(num_views=12, pixel_m=0.009, num_points=1000,
                              poisson=PoissonSettings(depth=6, num_threads=1))
    rep = generate_subject(tmp_path / "s", outfit_spec="tights", motion="walk", seconds=1, fps=10, frames=2,
                           split="extrapolation", test_motion="squat", test_frames=1, scanner=scanner,
                           workers=2, preview=False)
    assert rep.written == {"train": 2, "test": 1} and rep.skipped == 0
    assert set(rep.timings) == {"posing", "ray_casting", "poisson", "sampling", "writing"}
    info = json.loads((tmp_path / "s" / "subject.json").read_text())["settings"]
    assert info["split"]["kind"] == "extrapolation" and info["test_motion"]["name"]
    assert check_subject(tmp_path / "s").ok
    full = json.loads((tmp_path / "s" / "subject.json").read_text())
    frames = {f"{q.parent.name}/{q.stem}" for sp in ("train", "test") for q in (tmp_path / "s" / sp).glob("*.npz")}
    assert len(frames) == 3 and set(full["quality"]) == frames
    # a run killed after its frames landed but before subject.json was updated: the resume finds each
    # frame's measurements beside it
    (tmp_path / "s" / "subject.json").write_text(json.dumps({k: v for k, v in full.items() if k != "quality"}))
    again = generate_subject(tmp_path / "s", outfit_spec="tights", motion="walk", seconds=1, fps=10, frames=2,
                             split="extrapolation", test_motion="squat", test_frames=1, scanner=scanner,
                             workers=2, preview=False)
    assert again.skipped == 3 and sum(again.written.values()) == 0
    assert json.loads((tmp_path / "s" / "subject.json").read_text())["quality"] == full["quality"]


def test_cli_bad_input_is_one_line_error(tmp_path):
    with pytest.raises(ConfigError, match="test-motion"):
        _run("--out", str(tmp_path / "x"), "--split", "extrapolation", *TINY)
    with pytest.raises(ConfigError, match="poisson-depth"):
        _run("--out", str(tmp_path / "x"), "--poisson-depth", "20")
    with pytest.raises(ConfigError, match="body_surface"):
        from fite.synth import generate_subject

        generate_subject(tmp_path / "y", body_surface="skin")
    with pytest.raises(ConfigError, match="not found"):
        _run("--out", str(tmp_path / "x"), "--outfit", str(tmp_path / "missing.mhclo"))
