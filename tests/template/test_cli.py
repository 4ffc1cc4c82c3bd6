"""``fite template`` end to end on a tiny subject (tiny preset), resume included."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fite import testing
from fite.cli import COMMANDS, command_help
from fite.errors import DataError
from fite.template.commands import add_arguments, run
from fite.testing import write_template_subject


@pytest.fixture
def tiny_subject(tmp_path, tiny):
    return write_template_subject(tmp_path / "subj", tiny)


def _main(argv):
    import argparse

    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true", default=True)
    add_arguments(p)
    return run(p.parse_args(argv))


@pytest.mark.slow
def test_template_command_end_to_end_and_resume(tiny_subject):
    assert command_help(COMMANDS["template"]).startswith("stage 1")
    assert _main([str(tiny_subject), "--config", testing.config_file("template")]) == 0
    z = np.load(tiny_subject / "fite" / "template.npz")
    for k in ("verts_mesh", "faces_mesh", "weights_mesh", "verts_downsampled",
              "normals_downsampled", "weights_downsampled", "body_hash"):
        assert k in z
    assert z["weights_mesh"].shape == (len(z["verts_mesh"]), 6)
    assert (tiny_subject / "fite" / "template.png").is_file()
    run_dir = tiny_subject / "fite" / "template_run"
    ckpts = sorted((run_dir / "checkpoints").glob("step-*.pt"))
    assert [c.name for c in ckpts] == ["step-000000003.pt", "step-000000006.pt"]
    full = torch.load(ckpts[-1], weights_only=True)["model"]
    # resume from step 3 reproduces step 6 exactly
    ckpts[-1].unlink()
    assert _main([str(tiny_subject), "--config", testing.config_file("template"), "--resume"]) == 0
    again = torch.load(ckpts[-1], weights_only=True)["model"]
    for k in full:
        torch.testing.assert_close(again[k], full[k], rtol=0, atol=0)


def test_template_refuses_a_field_of_another_body(tiny_subject, smpl_like):
    smpl_like.save(tiny_subject / "body.npz")
    with pytest.raises(DataError, match="body_hash"):
        _main([str(tiny_subject), "--config", testing.config_file("template")])


def test_set_overrides_are_typed_and_checked():
    from fite._util.settings import parse_sets, replace_from
    from fite.errors import ConfigError

    base = testing.template_config()
    got = replace_from(base, parse_sets(["width=256", "lr=3e-4", "lr_decay=cosine", "prune=false",
                                         "hand_box=0.2,0.1,0.1", "init_joints=pelvis,left_hip"]))
    assert (got.width, got.lr, got.lr_decay, got.prune, got.hand_box, got.init_joints) == (
        256, 3e-4, "cosine", False, (0.2, 0.1, 0.1), ("pelvis", "left_hip"))
    for bad in ("nosuch=1", "width", "width=wide", "prune=maybe", "hand_box=1,2"):
        with pytest.raises(ConfigError, match="--set"):
            replace_from(base, parse_sets([bad]), where="--set")


def test_default_threads_is_every_core(monkeypatch):
    import os

    from fite.template.commands import default_threads

    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert default_threads() == 2
    monkeypatch.setattr(os, "cpu_count", lambda: None)
    assert default_threads() == 1


@pytest.mark.slow  # three template runs in four processes
def test_several_subjects_over_two_ranks(tmp_path):
    """`fite template a b --nproc 2`: each torchrun rank builds every 2nd subject; the templates equal
    those of one process building each subject alone."""
    import os
    import subprocess
    import sys

    import numpy as np

    from fite import testing
    from fite.data import Subject

    body = testing.tiny_body()
    subjects = [testing.write_template_subject(tmp_path / n, body) for n in ("a", "b")]
    cfg = testing.config_file("template")
    res = subprocess.run([sys.executable, "-m", "fite", "template", *map(str, subjects), "--config", cfg,
                          "--no-progress", "--nproc", "2"], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0, res.stderr[-2000:]
    assert "(rank 0 of 2)" in res.stdout and "(rank 1 of 2)" in res.stdout
    alone = testing.write_template_subject(tmp_path / "b_alone", body)
    assert subprocess.run([sys.executable, "-m", "fite", "template", str(alone), "--config", cfg, "--no-progress",
                           "--threads", "1"], capture_output=True, timeout=300).returncode == 0
    z1, z2 = np.load(Subject(subjects[1]).template_path), np.load(Subject(alone).template_path)
    np.testing.assert_array_equal(z1["verts_downsampled"], z2["verts_downsampled"])


def test_one_template_on_two_ranks(tmp_path):
    """`fite template a --nproc 2`: both ranks train the one template (DDP); rank 0 writes it once, the
    loss falls, and two such runs give the same template (each rank's draws are seeded per step)."""
    import os
    import subprocess
    import sys

    import numpy as np

    from fite import testing
    from fite.data import Subject

    body = testing.tiny_body()
    cfg = testing.write_config(tmp_path / "t.yaml", "template", testing.template_config(steps=12, batch_size=2,
                                                                                         checkpoint_every=6))
    paths = []
    for name in ("a", "a2"):
        subj = testing.write_template_subject(tmp_path / name, body)
        res = subprocess.run([sys.executable, "-m", "fite", "template", str(subj), "--config", cfg, "--no-progress",
                              "--nproc", "2"], capture_output=True, text=True, timeout=300,
                             env={**os.environ, "OMP_NUM_THREADS": "1"})
        assert res.returncode == 0, res.stderr[-2000:]
        assert "one template on 2 ranks (gloo)" in res.stdout and res.stdout.count("vertices") == 1
        paths.append(Subject(subj))
    log = [json.loads(line) for line in (paths[0].template_run_dir / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log][-1] == 12 and log[-1]["occ"] < log[0]["occ"]
    z1, z2 = np.load(paths[0].template_path), np.load(paths[1].template_path)
    np.testing.assert_array_equal(z1["verts_downsampled"], z2["verts_downsampled"])


def test_body_start_and_fourier_encoding_end_to_end_and_resume(tiny_subject):
    """``--set init=body encoding=fourier``: the template is written with those settings, and a resumed
    run continues from its checkpoint without fitting the body again (the same final weights)."""
    argv = [str(tiny_subject), "--config", testing.config_file("template"), "--set", "init=body", "--set",
            "init_steps=20", "--set", "encoding=fourier"]
    assert _main(argv) == 0
    z = np.load(tiny_subject / "fite" / "template.npz")
    settings = json.loads(str(z["settings"])) if "settings" in z else {}
    assert settings.get("init") == "body" and settings.get("encoding") == "fourier"
    ckpts = sorted((tiny_subject / "fite" / "template_run" / "checkpoints").glob("step-*.pt"))
    full = torch.load(ckpts[-1], weights_only=True)["model"]
    assert "fourier" in full
    ckpts[-1].unlink()
    assert _main(argv + ["--resume"]) == 0
    again = torch.load(ckpts[-1], weights_only=True)["model"]
    for k in full:
        torch.testing.assert_close(again[k], full[k], rtol=0, atol=0)


def test_published_mesh_and_points_resolutions_extract_two_meshes(tiny_subject):
    """``mesh_resolution`` below ``resolution`` (published: 256 and 512): the template points are the same
    farthest-point samples of the fine mesh as with one extraction, the template mesh is the coarse one."""
    base = testing.config_file("template")
    assert _main([str(tiny_subject), "--config", base, "--fresh"]) == 0
    one = dict(np.load(tiny_subject / "fite" / "template.npz"))
    assert _main([str(tiny_subject), "--config", base, "--fresh", "--set", "mesh_resolution=16"]) == 0
    two = dict(np.load(tiny_subject / "fite" / "template.npz"))
    for k in ("verts_downsampled", "normals_downsampled", "weights_downsampled"):
        np.testing.assert_array_equal(two[k], one[k])
    assert len(two["verts_mesh"]) < 0.6 * len(one["verts_mesh"])
    assert two["weights_mesh"].shape == (len(two["verts_mesh"]), one["weights_mesh"].shape[1])
    lo, hi = one["verts_mesh"].min(0), one["verts_mesh"].max(0)  # the same surface, coarser
    np.testing.assert_allclose(two["verts_mesh"].min(0), lo, atol=0.05)
    np.testing.assert_allclose(two["verts_mesh"].max(0), hi, atol=0.05)


def test_cuda_without_cuda_is_a_one_line_error(tiny_subject, capsys, monkeypatch):
    from fite.cli import main

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for command in (["template", str(tiny_subject)], ["train", str(tiny_subject.parent / "run"), "--subjects",
                                                      str(tiny_subject)], ["skinning", str(tiny_subject)]):
        assert main([*command, "--device", "cuda"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("fite: error: --device cuda: no CUDA device") and "\n" not in err, err
    assert main(["template", str(tiny_subject), "--device", "tpu"]) == 2
    assert "expected auto, cpu, cuda or cuda:<index>" in capsys.readouterr().err
    assert not (tiny_subject / "fite" / "template.npz").exists()  # refused before any work
