"""New data on a trained run: ``fite fit`` without a subject folder (the body, the run's skinning field or
a new one, a one-scan template), ``fite evaluate --scans`` on a folder of frames, and their errors."""

from __future__ import annotations

import csv
import dataclasses
import filecmp
import json
import shutil

import numpy as np
import pytest
import torch

from fite import cli, testing
from fite._util.io import load_npz
from fite._util.owned import recorded
from fite.data import ScanFrame, Subject, read_frame, write_frame
from fite.geometry.sampling import sample_surface
from fite.skinning import SkinningConfig, read_field_header, solve_skinning_field
from fite.skinning.io import save_skinning_field

FAST = ["--samples", "5000", "--poisson-depth", "6", "--workers", "1", "--no-progress"]
TEMPLATE = ["--template-set", "num_points=400"]  # the tiny avatar config keeps 400 template points


def _main(capsys, *argv) -> tuple[int, str, list[str]]:
    """``fite ARGV`` in this process: (exit code, stdout, stderr lines)."""
    capsys.readouterr()
    code = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err.strip().splitlines()


@pytest.fixture(scope="module")
def field_file(tmp_path_factory, avatar_body):
    """A 32³ skinning field of the avatar body, solved once (about a second)."""
    path = tmp_path_factory.mktemp("field") / "skinning.npz"
    field = solve_skinning_field(avatar_body, SkinningConfig(resolution=32)).field
    save_skinning_field(path, field, avatar_body.posed_vertices(field.canonical_pose).numpy())
    return path


@pytest.fixture(scope="module")
def trained(tmp_path_factory, avatar_body, field_file):
    """(run, subjects) of a one-epoch tiny run (stand-in templates) whose subjects carry the body's
    skinning field, trained once for this module; tests fit and evaluate into copies of the run."""
    import numba

    from fite import runtime

    root = tmp_path_factory.mktemp("trained")
    subjects = [testing.write_point_subject(root / "data" / "a", avatar_body, seed=1, offset=0.01),
                testing.write_point_subject(root / "data" / "b", avatar_body, seed=2, offset=0.03)]
    for s in subjects:
        (s / "fite").mkdir()
        shutil.copyfile(field_file, s / "fite" / "skinning.npz")
    n, m = torch.get_num_threads(), numba.get_num_threads()
    runtime.set_threads(1)
    try:
        code = cli.main(["train", str(root / "run"), "--subjects", *map(str, subjects), "--config",
                         testing.config_file("avatar"), "--stand-in", "--no-progress", "--epochs", "1"])
    finally:
        torch.set_num_threads(n)
        numba.set_num_threads(m)
    assert code == 0
    return root / "run", subjects


@pytest.fixture
def run_copy(trained, tmp_path):
    """A copy of the module's trained run, so each test writes its own fits and reports."""
    return shutil.copytree(trained[0], tmp_path / "runs" / "r")


def _scan(path, body, seed: int):
    """A closed scan of ``body`` in a random pose (mesh, and points with normals), as a frame file."""
    rng = np.random.default_rng(seed)
    pose = body.tpose.clone() + testing.random_pose(body.num_joints, scale=0.3, rng=rng).reshape(-1, 3)
    pose[0] = 0.0
    v = body.posed_vertices(pose).numpy()
    f = body.faces.numpy()
    s = sample_surface(v, f, 600, rng=rng)
    transl = rng.uniform(-0.1, 0.1, 3)
    write_frame(path, ScanFrame(pose.numpy(), transl, scan_v=v + transl, scan_f=f,
                                scan_pc=(s.points + transl).astype(np.float32), scan_n=s.normals.astype(np.float32)))
    return path


def _rows(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ----------------------------------------------------------------------------------- fite fit
def test_fit_without_subject_builds_the_outfit(run_copy, trained, tmp_path, capsys):
    run, a = run_copy, Subject(trained[1][0])
    scan = _scan(tmp_path / "new" / "jacket.npz", a.body, seed=7)  # a loose scan: no subject folder
    argv = ["fit", run, "--scan", scan, "--template-config", testing.config_file("template"), *TEMPLATE,
            "--no-progress", "--no-animate"]
    code, out, err = _main(capsys, *argv)
    assert code == 0, err
    folder = run / "fits" / "jacket"
    # the run's body and its trained subjects' skinning field, byte for byte; the scan in train/
    assert filecmp.cmp(folder / "body.npz", a.body_path, shallow=False)
    assert filecmp.cmp(folder / "fite" / "skinning.npz", a.skinning_path, shallow=False)
    assert filecmp.cmp(folder / "train" / "jacket.npz", scan, shallow=False)
    assert f"skinning field shared from {a.skinning_path}" in out and "template of jacket from 1 scan(s)" in out
    # a one-scan template of this body, with the points the run needs
    tpl = load_npz(folder / "fite" / "template.npz")
    assert str(tpl["body_hash"]) == a.body.hash and len(tpl["verts_downsampled"]) >= testing.avatar_config().num_points
    assert (folder / "fite" / "template_run" / "log.jsonl").is_file()
    # the fitted features beside them, and the record of what was made
    g = torch.load(folder / "features.pt", weights_only=True)
    cfg = testing.avatar_config()
    assert g.shape == (cfg.c_geom, cfg.num_points) and g.dtype == torch.float32 and torch.isfinite(g).all()
    info = json.loads((folder / "fit.json").read_text())
    assert info["subject"] == str(folder.resolve()) and info["prepared"]["skinning"].startswith("shared from")
    assert info["prepared"]["template"].startswith("built") and info["prepared"]["source"] is None
    assert set(info["prepared"]["seconds"]) == {"body_and_scan", "skinning", "template"}
    assert Subject(folder).info["built_by"] == "fite fit"
    assert {"fits/jacket/fite/template.npz", "fits/jacket/features.pt"} <= recorded(run)
    # a second fit keeps the folder as it is and fits again
    mtime = (folder / "fite" / "template.npz").stat().st_mtime_ns
    code, out, err = _main(capsys, *argv)
    assert code == 0, err
    assert "template of" not in out and (folder / "fite" / "template.npz").stat().st_mtime_ns == mtime
    assert Subject(folder).info["skinning"].startswith("shared from")  # what the first fit made


@pytest.mark.slow  # a skinning solve, a template and an animation, ~6 s
def test_fit_on_another_body_solves_a_new_field(run_copy, trained, tmp_path, capsys):
    run, a = run_copy, Subject(trained[1][0])
    body = dataclasses.replace(a.body, vertices=a.body.vertices * 1.05, joints=a.body.joints * 1.05, _hash=[])
    assert body.hash != a.body.hash
    src = tmp_path / "data" / "tall"  # a subject folder of another body: one training scan, test frames
    src.mkdir(parents=True)
    body.save(src / "body.npz")
    scan = _scan(src / "train" / "0000.npz", body, seed=3)
    for k in range(2):
        _scan(src / "test" / f"{k:04d}.npz", body, seed=10 + k)
    code, out, err = _main(capsys, "fit", run, "--scan", scan, "--skinning-preset", "tiny", "--template-config",
                           testing.config_file("template"), *TEMPLATE, "--no-progress")
    assert code == 0, err
    folder = run / "fits" / "tall"  # named after the folder the scan lies in
    assert f"body {body.hash} differs from the run's subjects' ({a.body.hash})" in out
    assert "solving a new skinning field (preset tiny, 32³)" in out
    head = read_field_header(folder / "fite" / "skinning.npz")
    assert head["body_hash"] == body.hash and head["resolution"] == 32
    assert filecmp.cmp(folder / "body.npz", src / "body.npz", shallow=False)
    info = json.loads((folder / "fit.json").read_text())
    assert info["prepared"]["skinning"] == "solved (tiny, 32³)" and info["prepared"]["source"] == str(src.resolve())
    assert len(list((folder / "animate").glob("frame-*.ply"))) == 2  # the source folder's test motion


def test_shared_field_is_found_by_body_hash(tiny_subjects, field_file, avatar_body):
    from fite.avatar.new_outfit import outfit_name, run_body_path, scan_source, shared_field
    from fite.errors import DataError

    a, b = (Subject(p) for p in tiny_subjects)
    assert shared_field(avatar_body.hash, [a, b]) is None  # no field yet
    (b.artefact_dir).mkdir()
    shutil.copyfile(field_file, b.skinning_path)
    assert shared_field(avatar_body.hash, [a, b]) == b.skinning_path
    other = dataclasses.replace(avatar_body, vertices=avatar_body.vertices + 1e-3, _hash=[])
    assert other.hash != avatar_body.hash and shared_field(other.hash, [a, b]) is None
    assert run_body_path([a, b]) == a.body_path
    other.save(b.body_path)
    with pytest.raises(DataError, match="2 bodies"):
        run_body_path([Subject(p) for p in tiny_subjects])  # fresh views: Subject caches its body
    scan = a.root / "train" / "0000.npz"
    assert scan_source(scan) == a.root.resolve() and outfit_name(scan) == "a"
    loose = a.root.parent / "loose.npz"
    shutil.copyfile(scan, loose)
    assert scan_source(loose) is None and outfit_name(loose) == "loose"


def test_fit_refuses_bad_scans_in_one_line(run_copy, trained, tmp_path, capsys):
    run, subjects = run_copy, trained[1]
    points_only = subjects[0] / "train" / "0000.npz"  # no closed mesh: no one-scan template
    loose = tmp_path / "points.npz"
    shutil.copyfile(points_only, loose)
    text = tmp_path / "notes.npz"
    text.write_text("not an npz")
    fr = read_frame(_scan(tmp_path / "full.npz", Subject(subjects[0]).body, seed=1))
    wrong_joints = tmp_path / "joints.npz"
    write_frame(wrong_joints, dataclasses.replace(fr, pose=fr.pose[:5]))
    for scan, words in ((loose, ("scan_v", "scan_f", "closed mesh")), (text, ()), (wrong_joints, ("'pose'", "24"))):
        code, _, err = _main(capsys, "fit", run, "--scan", scan, "--no-progress")
        assert code == 2 and len(err) == 1 and err[0].startswith("fite: error:") and str(scan) in err[0], err
        assert all(w in err[0] for w in words), err
    assert not (run / "fits" / "points" / "fite").exists()  # refused before anything was built
    code, _, err = _main(capsys, "fit", run, "--scan", points_only, "--no-progress")  # named after subject a
    assert code == 2 and len(err) == 1 and "a trained subject" in err[0], err
    code, _, err = _main(capsys, "fit", run, "--scan", loose, "--evaluate", "1", "--no-progress")
    assert code == 2 and len(err) == 1 and "no test frames" in err[0] and "--scans" in err[0], err


# ----------------------------------------------------------------------------------- fite evaluate --scans
@pytest.mark.slow  # three evaluations, ~15 s
def test_scans_folder_scores_as_the_split(run_copy, trained, tmp_path, capsys, pushed_avatar):
    """A folder holding exactly subject a's test frames gives the split evaluation's numbers for a; a
    fitted outfit is measured on it the same way."""
    tiny_run, tiny_subjects = run_copy, trained[1]
    pushed_avatar()
    code, _, err = _main(capsys, "evaluate", tiny_run, "--minimal-body", *FAST)
    assert code == 0, err
    report = tiny_run / "report"
    split_csv = (report / "metrics_test.csv").read_text()
    scans = tmp_path / "new_a"
    shutil.copytree(tiny_subjects[0] / "test", scans)
    code, out, err = _main(capsys, "evaluate", tiny_run, "--subject", "a", "--scans", scans, "--minimal-body", *FAST)
    assert code == 0, err
    paths = {k: report / f"{stem}_scans-new_a.{k}" for k, stem in
             (("csv", "metrics"), ("md", "metrics"), ("json", "metrics"), ("png", "errors"))}
    assert all(p.is_file() and str(p) in out for p in paths.values())
    assert (report / "metrics_test.csv").read_text() == split_csv  # the split's report stays
    mine = _rows(paths["csv"])
    theirs = [r for r in _rows(report / "metrics_test.csv") if r["subject"] == "a"]
    assert len(mine) == 2 and mine == theirs  # every column, to the last printed digit
    blob = json.loads(paths["json"].read_text())
    assert blob["settings"]["scans"] == str(scans.resolve()) and blob["settings"]["subject"] == "a"
    assert blob["subjects"]["a"]["folder"] == str(scans)
    md = paths["md"].read_text()
    assert f"on the scans in {scans}" in md and "| fite (avatar) |" in md and "| base (LBS-posed template) |" in md
    # an outfit fitted on a stand-in template: of a's body with a's seed, so its base and naked body are a's
    loose = shutil.copyfile(tiny_subjects[0] / "train" / "0000.npz", tmp_path / "jacket.npz")
    code, _, err = _main(capsys, "fit", tiny_run, "--scan", loose, "--stand-in", "--no-progress", "--no-animate")
    assert code == 0, err
    out_dir = tmp_path / "jacket_report"
    code, _, err = _main(capsys, "evaluate", tiny_run, "--subject", "jacket", "--scans", scans, "--minimal-body",
                         "--out", out_dir, *FAST)
    assert code == 0, err
    fitted = _rows(out_dir / "metrics_scans-new_a.csv")
    assert [r["subject"] for r in fitted] == ["jacket", "jacket"] and [r["frame"] for r in fitted] == ["0000", "0001"]
    for c in ("base_chamfer_x1e5", "base_cos_sim", "minimal_chamfer_x1e5", "minimal_cos_sim"):
        assert [r[c] for r in fitted] == [r[c] for r in theirs], c


def test_scans_errors_are_one_line(run_copy, trained, tmp_path, capsys):
    tiny_run, tiny_subjects = run_copy, trained[1]
    empty = tmp_path / "empty"
    empty.mkdir()
    broken = tmp_path / "broken"
    broken.mkdir()
    fr = read_frame(tiny_subjects[0] / "test" / "0000.npz")
    write_frame(broken / "0000.npz", ScanFrame(fr.pose, fr.transl))  # the pose alone, no scan points
    cases = ((["--subject", "a", "--scans", empty], (str(empty), "no frame files")),
             (["--subject", "a", "--scans", broken], (str(broken / "0000.npz"), "scan_pc")),
             (["--subject", "a", "--scans", tmp_path / "missing"], ("folder not found",)),
             (["--subject", "nobody", "--scans", broken], ("no subject 'nobody'",)),
             (["--scans", broken], ("--subject",)),
             (["--scans", broken, "--subject", "a", "--split", "train"], ("give one source",)))
    for more, words in cases:
        code, _, err = _main(capsys, "evaluate", tiny_run, *more, *FAST)
        assert code == 2 and len(err) == 1 and err[0].startswith("fite: error:"), (more, err)
        assert all(w in err[0] for w in words), (more, err)
    assert not list((tiny_run / "report").glob("metrics_scans-*"))


def test_scans_report_names(tmp_path):
    from fite.avatar.evaluate import FrameSource
    from fite.errors import ConfigError

    assert FrameSource().name == "test" and FrameSource("extrapolation").description == "the extrapolation split"
    walk = FrameSource(subject="skirt", scans=tmp_path / "skirt_walk")
    assert walk.name == "scans-skirt_walk" and walk.description == f"the scans in {tmp_path / 'skirt_walk'}"
    # another subject folder's split: its parent names it, so two subjects' test folders keep apart
    assert FrameSource(subject="skirt", scans=tmp_path / "jacket" / "test").name == "scans-jacket-test"
    with pytest.raises(ConfigError, match="--subject"):
        FrameSource(scans=tmp_path)
    with pytest.raises(ConfigError, match="split 'val'"):
        FrameSource("val")
