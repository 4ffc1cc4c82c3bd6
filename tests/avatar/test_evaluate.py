"""``fite evaluate`` end to end on a tiny run, skipped frames, a missing split, and the error colours."""

from __future__ import annotations

import argparse
import csv
import json

import numpy as np
import pytest

from fite import testing
from fite.avatar.commands import evaluate as evaluate_command
from fite.avatar.commands import train as train_command
from fite.avatar.evaluate import ERROR_VMAX_M, distance_colors, spaced_frames
from fite.cli import _common_parser, build_parser
from fite.data import ScanFrame, read_frame, write_frame
from fite.errors import DataError

PAD = 4  # contact_sheet's padding
FAST = ["--samples", "5000", "--poisson-depth", "6", "--no-progress"]


def _run(mod, argv):
    p = argparse.ArgumentParser(parents=[_common_parser()])
    mod.add_arguments(p)
    return mod.run(p.parse_args(argv))


@pytest.fixture
def tiny_run(tmp_path, tiny_subjects):
    run = tmp_path / "runs" / "r"
    a, b = (str(p) for p in tiny_subjects)
    assert _run(train_command, [str(run), "--subjects", a, b, "--config", testing.config_file("avatar"), "--stand-in",
                                "--no-progress", "--epochs", "1"]) == 0
    return run


def _pushed_avatar(monkeypatch, push: float = 0.01) -> None:
    """Make the avatar the base output pushed ``push`` metres along its normals.

    Four training steps leave the tiny avatar's normals random, so its Poisson meshes are open and
    every frame would be skipped; this stand-in avatar is measurable and, as the scans are the body
    pushed out by 1 cm (a) and 3 cm (b), it must beat the base on both subjects.
    """
    from fite.avatar import animate, evaluate

    real = animate.predict

    def predict(model, g, sd, poses, transl, *, batch_size=4, base=False):
        out = real(model, g, sd, poses, transl, batch_size=batch_size, base=True)
        return out if base else animate.Prediction(out.x + push * out.n, out.n)

    monkeypatch.setattr(animate, "predict", predict)
    monkeypatch.setattr(evaluate, "predict", predict)


def test_evaluate_end_to_end(tiny_run, tiny_subjects, monkeypatch, capsys):
    from PIL import Image

    _pushed_avatar(monkeypatch)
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
