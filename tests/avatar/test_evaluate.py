"""``fite evaluate`` end to end on a tiny run, skipped frames, a missing split, the error colours, and
several runs in one table."""

from __future__ import annotations

import argparse
import csv
import json
import shutil
from types import SimpleNamespace

import numpy as np
import pytest

from fite import testing
from fite.avatar.commands import evaluate as evaluate_command
from fite.avatar.commands import train as train_command
from fite.avatar.evaluate import ERROR_VMAX_M, comparisons, distance_colors, run_rows, spaced_frames
from fite.cli import _common_parser, build_parser
from fite.data import ScanFrame, read_frame, write_frame
from fite.errors import DataError

PAD = 4  # contact_sheet's padding
FAST = ["--samples", "5000", "--poisson-depth", "6", "--no-progress"]


def _run(mod, argv):
    p = argparse.ArgumentParser(parents=[_common_parser()])
    mod.add_arguments(p)
    return mod.run(p.parse_args(argv))


def _train_tiny(run, subjects, *more):
    """A one-epoch tiny run on stand-in templates of ``subjects`` (``more``: extra flags, e.g. a seed)."""
    assert _run(train_command, [str(run), "--subjects", *map(str, subjects), "--config", testing.config_file("avatar"),
                                "--stand-in", "--no-progress", "--epochs", "1", *more]) == 0
    return run


@pytest.fixture
def tiny_run(tmp_path, tiny_subjects):
    return _train_tiny(tmp_path / "runs" / "r", tiny_subjects)


def test_evaluate_end_to_end(tiny_run, tiny_subjects, pushed_avatar, capsys, monkeypatch):
    from PIL import Image

    pushed_avatar()
    broken = tiny_subjects[1] / "test" / "0001.npz"  # 10 scan points: too few for a Poisson mesh
    fr = read_frame(broken)
    write_frame(broken, ScanFrame(fr.pose, fr.transl, scan_pc=fr.scan_pc[:10], scan_n=fr.scan_n[:10]))
    capsys.readouterr()
    assert _run(evaluate_command, [str(tiny_run), "--minimal-body", *FAST]) == 0
    printed = capsys.readouterr().out
    report = tiny_run / "report"
    paths = {k: report / f"{s}_test.{k}" for k, s in
             (("csv", "metrics"), ("md", "metrics"), ("json", "metrics"), ("png", "errors"))}
    for p in paths.values():
        assert p.is_file() and str(p) in printed
    assert "1 skipped" in printed

    blob = json.loads(paths["json"].read_text())
    subj = blob["subjects"]
    assert list(subj) == ["a", "b"] and blob["settings"]["poisson_depth"] == 6
    assert (subj["a"]["num_frames"], subj["a"]["skipped"]) == (2, 0)
    assert (subj["b"]["num_frames"], subj["b"]["skipped"], subj["b"]["frames"]) == (1, 1, ["0000"])
    with open(paths["csv"], newline="") as f:
        rows = list(csv.DictReader(f))
    cols = ("chamfer_x1e5", "cos_sim", "base_chamfer_x1e5", "base_cos_sim", "minimal_chamfer_x1e5",
            "minimal_cos_sim")
    assert len(rows) == 3 and list(rows[0])[:6] == ["subject", "frame", *cols[:4]]
    for name, info in subj.items():
        mine = [r for r in rows if r["subject"] == name]
        assert [r["frame"] for r in mine] == info["frames"]
        for c in cols:  # the JSON means, recomputed from the CSV
            vals = np.array([float(r[c]) for r in mine])
            assert np.isfinite(vals).all() and (vals > 0).all(), (name, c)
            np.testing.assert_allclose(info[f"mean_{c}"], vals.mean(), rtol=1e-8)
            np.testing.assert_allclose(info[c], vals, rtol=1e-8)
    assert all(float(r[c]) <= 1.0 for r in rows for c in cols if "cos" in c)
    # Known ordering (sparse tiny meshes are noisy, so by majority and on the 3 cm subject).
    assert sum(float(r["chamfer_x1e5"]) < float(r["base_chamfer_x1e5"]) for r in rows) >= 2
    assert subj["b"]["mean_chamfer_x1e5"] < subj["b"]["mean_base_chamfer_x1e5"]

    md = paths["md"].read_text()
    for label in ("minimal body (naked, LBS-posed)", "base (LBS-posed template)", "fite (avatar)"):
        assert sum(ln.startswith(f"| {label} |") for ln in md.splitlines()) == 1, label
    assert "a d_cham ×1e5" in md and "b S_cos" in md and "mean d_cham" in md and "+1 skipped" in md
    assert md in printed
    # the avatar/base row and the printed summary: ratios of the per-subject means
    ratio_row = next(ln for ln in md.splitlines() if ln.startswith("| avatar / base"))
    for name, info in subj.items():
        q = info["mean_chamfer_x1e5"] / info["mean_base_chamfer_x1e5"]
        assert f"{q:.2f}×" in ratio_row and f"{name} {q:.2f}×" in printed
    # every frame worse than its base is listed, and no other
    worse = [(r["subject"], r["frame"]) for r in rows if float(r["chamfer_x1e5"]) > float(r["base_chamfer_x1e5"])]
    listed = [ln for ln in md.splitlines() if ln.startswith("- ") and "vs base" in ln]
    assert len(listed) == len(worse) and all(any(ln.startswith(f"- {a} {f}:") for ln in listed) for a, f in worse)

    img = np.asarray(Image.open(paths["png"]).convert("RGB"))
    assert img.shape[1] == PAD + 3 * (256 + PAD)  # avatar, base, scan at 256 px
    assert 2 * 256 < img.shape[0] < 2 * 256 + 200  # a row per subject, title, labels, colour bar
    assert (img < 250).any(axis=2).mean() >= 0.05  # not blank
    bar = img[-10:-4, PAD + 2: -PAD - 2].astype(int)  # the colour bar runs from dark to bright
    assert bar[:, :5].sum() < bar[:, -5:].sum()
    # the frames were measured in 2 worker processes (the default); one process gives the same numbers
    single = tiny_run / "single"
    assert _run(evaluate_command, [str(tiny_run), "--minimal-body", "--workers", "1", "--out", str(single), *FAST]) == 0
    assert (single / "metrics_test.csv").read_text() == paths["csv"].read_text()
    # Evaluated again into the same report, every measurement is read from report/measure_cache: only
    # the broken frame's ground truth is meshed again (its failure is not stored); --no-cache meshes all.
    from fite.geometry import poisson

    calls, real = [], poisson.closed_poisson_mesh
    monkeypatch.setattr(poisson, "closed_poisson_mesh", lambda *a, **k: calls.append(len(a[0])) or real(*a, **k))
    again = ["--minimal-body", "--workers", "1", *FAST]
    assert _run(evaluate_command, [str(tiny_run), *again]) == 0
    assert paths["csv"].read_text() == (single / "metrics_test.csv").read_text() and calls == [10]
    assert _run(evaluate_command, [str(tiny_run), *again, "--no-cache"]) == 0
    measured = 3 * 3  # 3 frames: the truth, the avatar and the base
    assert paths["csv"].read_text() == (single / "metrics_test.csv").read_text() and len(calls) == 2 + measured


def test_real_avatar_library_call_and_missing_split(tiny_run, tmp_path, capsys):
    from PIL import Image

    from fite.avatar.evaluate import evaluate_run
    from fite.cli import main

    res = evaluate_run(tiny_run, max_frames=1, num_samples=2000, poisson_depth=5,
                       views=("front", "side"), render_size=96, out_dir=tmp_path / "rep", progress=False)
    assert [len(s.frames) + s.skipped for s in res.subjects] == [1, 1]
    assert res.skipped == sum(s.skipped for s in res.subjects)
    assert set(res.paths) == {"csv", "md", "json", "png"} and res.paths["md"].parent == tmp_path / "rep"
    assert "fite (avatar)" in res.table and "minimal body" not in res.table
    with open(res.paths["csv"], newline="") as f:
        assert len(list(csv.DictReader(f))) == sum(len(s.frames) for s in res.subjects)
    img = np.asarray(Image.open(res.paths["png"]).convert("RGB"))
    assert img.shape[1] == PAD + 6 * (96 + PAD)  # two views × (avatar, base, scan)

    with pytest.raises(DataError, match=r"extrapolation: no extrapolation frames of subject a") as e:
        _run(evaluate_command, [str(tiny_run), "--split", "extrapolation", "--no-progress"])
    assert "\n" not in str(e.value)
    capsys.readouterr()
    assert main(["evaluate", str(tiny_run), "--split", "extrapolation", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fite: error:") and "extrapolation" in err[0]


def test_registered_in_cli():
    args = build_parser().parse_args(["evaluate", "runs/x", "--frames", "3", "--split", "train"])
    assert args._module == "fite.avatar.commands.evaluate" and args.frames == 3
    assert (args.poisson_depth, args.samples, args.out, args.minimal_body) == (9, 200_000, None, False)


def test_distance_colors_match_brute_force():
    import matplotlib

    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.03, 0.03, (50, 3))
    ref = rng.uniform(-0.03, 0.03, (40, 3))
    colors, dist = distance_colors(pts, ref)
    brute = np.sqrt(((pts[:, None, :] - ref[None, :, :]) ** 2).sum(-1)).min(1)  # tiny: N×M is fine
    np.testing.assert_allclose(dist, brute, rtol=1e-12, atol=1e-15)
    want = matplotlib.colormaps["viridis"](np.clip(brute / ERROR_VMAX_M, 0, 1))[:, :3]
    np.testing.assert_allclose(colors, want, atol=1e-12)
    assert colors.shape == (50, 3) and (colors >= 0).all() and (colors <= 1).all()
    # An exact hit is the bottom colour; a far point clips to the top colour.
    c, d = distance_colors(np.array([[0.0, 0, 0], [1.0, 0, 0]]), np.zeros((1, 3)))
    np.testing.assert_allclose(d, [0.0, 1.0])
    np.testing.assert_allclose(c, matplotlib.colormaps["viridis"]([0.0, 1.0])[:, :3])


def test_spaced_frames():
    assert spaced_frames(list(range(10)), 3) == [0, 4, 9]  # as evaluate_frames picks them
    assert spaced_frames(list(range(3)), None) == [0, 1, 2] and spaced_frames([1, 2], 5) == [1, 2]


def _csv_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_two_runs_in_one_table(tiny_run, tiny_subjects, pushed_avatar, capsys):
    """Two runs of the same subjects: one table with both rows and the ratio rows, and each run's numbers
    those of evaluating it alone (the shared ground-truth mesh changes nothing)."""
    from PIL import Image

    pushed_avatar()  # a second seed gives other stand-in template points, so other numbers
    other = _train_tiny(tiny_run.parent / "r2", tiny_subjects, "--seed", "1")
    fast = ["--frames", "1", "--minimal-body", "--workers", "1", *FAST]
    capsys.readouterr()
    assert _run(evaluate_command, [str(tiny_run), str(other), *fast]) == 0
    printed = capsys.readouterr().out
    report = tiny_run / "report"
    assert not (report / "metrics_test.csv").exists()  # a single-run report keeps its names
    md = (report / "metrics_test_compare.md").read_text()
    assert md in printed and str(report / "errors_test_compare.png") in printed
    labels = [ln.split(" | ")[0].removeprefix("| ") for ln in md.splitlines() if ln.startswith("| ")][1:]
    assert labels == ["minimal body (naked, LBS-posed)", "base (LBS-posed template of runs/r)", "fite (runs/r)",
                      "fite (runs/r2)", "fite (runs/r) / base (d_cham ratio; S_cos difference)",
                      "fite (runs/r2) / base (d_cham ratio; S_cos difference)",
                      "fite (runs/r2) / fite (runs/r) (d_cham ratio; S_cos difference)"]
    for line in ("fite (runs/r) / base Chamfer on test: a ", "fite (runs/r2) / fite (runs/r) Chamfer on test: a "):
        assert line in printed

    rows = _csv_rows(report / "metrics_test_compare.csv")
    assert list(rows[0]) == ["subject", "frame", "fite_r_chamfer_x1e5", "fite_r_cos_sim", "fite_r2_chamfer_x1e5",
                             "fite_r2_cos_sim", "base_chamfer_x1e5", "base_cos_sim", "minimal_chamfer_x1e5",
                             "minimal_cos_sim"]
    alone = {}
    for run in (tiny_run, other):
        assert _run(evaluate_command, [str(run), "--out", str(run / "alone"), *fast]) == 0
        alone[run.name] = _csv_rows(run / "alone" / "metrics_test.csv")
    assert [(r["subject"], r["frame"]) for r in rows] == [(r["subject"], r["frame"]) for r in alone["r"]]
    assert len(rows) == 2
    for both, r1, r2 in zip(rows, alone["r"], alone["r2"], strict=True):
        for c in ("chamfer_x1e5", "cos_sim"):
            assert (both[f"fite_r_{c}"], both[f"fite_r2_{c}"]) == (r1[c], r2[c])
            assert (both[f"base_{c}"], both[f"minimal_{c}"]) == (r1[f"base_{c}"], r1[f"minimal_{c}"])
        assert both["fite_r_chamfer_x1e5"] != both["fite_r2_chamfer_x1e5"]

    blob = json.loads((report / "metrics_test_compare.json").read_text())
    assert blob["settings"]["runs"] == [str(tiny_run.resolve()), str(other.resolve())]
    for name, info in blob["subjects"].items():
        mine = [r for r in rows if r["subject"] == name]
        np.testing.assert_allclose(info["mean_fite_r2_chamfer_x1e5"],
                                   np.mean([float(r["fite_r2_chamfer_x1e5"]) for r in mine]), rtol=1e-8)
    img = np.asarray(Image.open(report / "errors_test_compare.png").convert("RGB"))
    assert img.shape[1] == PAD + 4 * (256 + PAD)  # each run, the base, the scan


def test_runs_with_other_subjects_are_refused(tiny_run, capsys):
    import yaml

    from fite.cli import main

    swapped = tiny_run.parent / "swapped"
    shutil.copytree(tiny_run, swapped)
    cfg = yaml.safe_load((swapped / "config.yaml").read_text())
    cfg["subjects"] = cfg["subjects"][::-1]
    (swapped / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    capsys.readouterr()
    assert main(["evaluate", str(tiny_run), str(swapped), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(tiny_run) in err[0] and str(swapped) in err[0] and "a, b" in err[0]
    assert "b, a" in err[0]
    assert not (tiny_run / "report" / "metrics_test_compare.md").exists()
    assert main(["evaluate", str(tiny_run), str(tiny_run), "--no-progress"]) == 2
    assert "given twice" in capsys.readouterr().err
    assert main(["evaluate", str(tiny_run), str(swapped), "--print-config"]) == 0
    docs = list(yaml.safe_load_all(capsys.readouterr().out))
    assert [d["subjects"] for d in docs] == [cfg["subjects"][::-1], cfg["subjects"]]


def test_one_subject_run_beside_a_multi_subject_run(tiny_run, tiny_subjects, pushed_avatar, capsys):
    """With --subject, a run of that outfit alone is compared with a run of several: one table, the
    one-subject run's numbers those of evaluating it alone; a run without the subject is refused."""
    from fite.cli import main

    pushed_avatar()
    single = _train_tiny(tiny_run.parent / "single", tiny_subjects[:1], "--seed", "1")
    fast = ["--frames", "1", "--workers", "1", *FAST]
    capsys.readouterr()
    assert main(["evaluate", str(tiny_run), str(single), "--subject", "a", *fast]) == 0
    rows = _csv_rows(tiny_run / "report" / "metrics_test_compare.csv")
    assert {r["subject"] for r in rows} == {"a"} and len(rows) == 1
    assert main(["evaluate", str(single), "--out", str(single / "alone"), *fast]) == 0
    (alone,) = _csv_rows(single / "alone" / "metrics_test.csv")
    assert rows[0]["fite_single_chamfer_x1e5"] == alone["chamfer_x1e5"]
    capsys.readouterr()
    assert main(["evaluate", str(tiny_run), str(single), "--subject", "b", *fast]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(single) in err[0] and "'b'" in err[0]
    assert main(["evaluate", str(tiny_run), str(single), *fast]) == 2  # without --subject: same subjects only
    assert "same subjects" in capsys.readouterr().err


def test_run_rows_name_each_run_once(tmp_path):
    from fite.avatar.evaluate import SINGLE_ROWS, _base_run

    rows = run_rows([tmp_path / "runs" / "pop", tmp_path / "runs" / "demo"], ["pop", "fite"])
    assert [(r.label, r.short, r.prefix) for r in rows] == [("pop (runs/pop)", "pop", "pop_"),
                                                             ("fite (runs/demo)", "fite", "fite_")]
    assert [r.field for r in rows] == ["", "fite"]  # the first run fills SubjectMetrics.chamfer/cos
    base = SINGLE_ROWS["base"]
    assert [(n.short, d.short) for n, d in comparisons([base, *rows])] == [("pop", "base"), ("fite", "base"),
                                                                           ("fite", "pop")]
    same = run_rows([tmp_path / "x" / "r", tmp_path / "y" / "r"], ["fite", "fite"])
    assert [r.prefix for r in same] == ["fite_r_1_", "fite_r_2_"] and same[1].short == "fite (y/r)"
    runs = [SimpleNamespace(cfg=SimpleNamespace(method=m)) for m in ("pop", "fite", "fite")]
    assert _base_run(runs) is runs[1] and _base_run(runs[:1]) is runs[0]
