"""The Python API (``fite.load_run``, ``Run``, ``fite.load_body``) on a tiny trained run, against the CLI."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

import fite
from fite import testing
from fite.avatar import io
from fite.avatar.commands import animate as animate_command
from fite.avatar.commands import train as train_command
from fite.cli import _common_parser
from fite.errors import ConfigError, DataError


def _run(mod, argv):
    p = argparse.ArgumentParser(parents=[_common_parser()])
    mod.add_arguments(p)
    return mod.run(p.parse_args(argv))


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory, avatar_body):
    """One tiny run for the module's tests (each writes only outside it, or into a copy)."""
    from fite.testing import write_point_subject

    root = tmp_path_factory.mktemp("api")
    a, b = (str(write_point_subject(root / "data" / n, avatar_body, num_train=4, num_test=2, seed=s, offset=o))
            for n, s, o in (("a", 1, 0.01), ("b", 2, 0.03)))
    run = root / "runs" / "r"
    assert _run(train_command, [str(run), "--subjects", a, b, "--config", testing.config_file("avatar"),
                                "--stand-in", "--no-progress", "--epochs", "1"]) == 0
    return run


def test_run_animates_exports_and_evaluates_as_the_cli_does(tmp_path, trained_run):
    run = fite.load_run(trained_run)
    assert run.subjects == ["a", "b"] and run.method == "fite" and run.fitted == []
    assert run.subject("a").root == trained_run.parents[1] / "data" / "a"
    anim = run.animate("a")  # the subject's test frames
    num_test = len(run.subject("a").frame_paths("test"))
    assert anim.points.shape == (num_test, run.config.num_points, 3) == anim.normals.shape
    np.testing.assert_allclose(np.linalg.norm(anim.normals, axis=-1), 1.0, atol=1e-5)

    out = tmp_path / "cli"  # the command writes the same points
    assert _run(animate_command, [str(trained_run), "--subject", "a", "--out", str(out), "--no-progress",
                                  "--no-gif"]) == 0
    for k in range(num_test):
        x, n = io.read_points_ply(out / f"frame-{k:05d}.ply")
        np.testing.assert_allclose(x, anim.points[k], atol=1e-6)
        np.testing.assert_allclose(n, anim.normals[k], atol=1e-6)

    again = run.animate("a", (anim.poses, anim.transl))  # the same poses given as arrays
    np.testing.assert_array_equal(again.points, anim.points)
    two = run.animate("a", frames=2)
    np.testing.assert_array_equal(two.points, anim.points[[0, num_test - 1]])

    files = run.export("a", tmp_path / "api", formats="npz")
    with np.load(files.npz, allow_pickle=False) as z:
        np.testing.assert_allclose(z["points"], anim.points, atol=1e-6)



def test_run_evaluate_equals_the_command(tmp_path, trained_run, pushed_avatar):
    import json

    from fite.avatar.commands import evaluate as evaluate_command

    pushed_avatar()
    res = fite.load_run(trained_run).evaluate("test", frames=1, poisson_depth=6, samples=5000,
                                              out=tmp_path / "api")
    assert [s.name for s in res.subjects] == ["a", "b"] and "| a" in res.table
    assert _run(evaluate_command, [str(trained_run), "--frames", "1", "--poisson-depth", "6", "--samples", "5000",
                                   "--out", str(tmp_path / "cli"), "--workers", "1", "--no-progress"]) == 0
    cli = json.loads((tmp_path / "cli" / "metrics_test.json").read_text())
    api = json.loads((tmp_path / "api" / "metrics_test.json").read_text())
    assert cli["subjects"] == api["subjects"]
    for s in res.subjects:
        assert 0 < s.mean("chamfer") < s.mean("chamfer_base")  # the scans are the body pushed out 1-3 cm


def test_run_settings_change_inference_only(trained_run):
    base = fite.load_run(trained_run).animate("a", base=True)
    tpl = fite.load_run(trained_run, settings={"output_normals": "template"})
    assert tpl.config.output_normals == "template"
    anim = tpl.animate("a")
    np.testing.assert_allclose(anim.normals, base.normals, atol=1e-6)  # the template's posed normals
    assert not np.allclose(anim.points, base.points)  # the points are still the avatar's
    with pytest.raises(ConfigError, match="fixed by training"):
        fite.load_run(trained_run, settings={"epochs": 3})
    with pytest.raises(DataError, match="no subject 'zz'"):
        fite.load_run(trained_run).animate("zz")


def test_load_body_and_subject(tmp_path, trained_run):
    assert fite.Subject is fite.data.Subject
    body = fite.load_run(trained_run).subject("a").body
    path = tmp_path / "body.npz"
    body.save(path)
    loaded = fite.load_body(path)
    np.testing.assert_array_equal(loaded.vertices.numpy(), body.vertices.numpy())
    with pytest.raises(ConfigError, match="Anny body only"):
        fite.load_body(path, height=0.5)


def test_run_fits_a_new_outfit_and_animates_it(tmp_path, trained_run, subject_factory):
    import shutil

    run = fite.load_run(shutil.copytree(trained_run, tmp_path / "r"))  # fitting writes into the run
    new = subject_factory(tmp_path / "data" / "c", run.subject("a").body, seed=5, offset=0.02)
    res = run.fit(new / "train" / "0000.npz", subject=new, stand_in=True, iterations=3)
    assert res.info["iterations"] == 3 and run.fitted == ["c"]
    anim = run.animate("c", frames=1)
    assert anim.points.shape == (1, run.config.num_points, 3) and np.isfinite(anim.points).all()
