"""``fite train RUN --method snarf``: one SNARF per outfit in its run folder, checkpoints and resume."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml

from fite.cli import main
from fite.testing import tiny_body, write_closed_subject, write_template_subject


@pytest.fixture
def snarf_subject(tmp_path):
    return write_template_subject(tmp_path / "data" / "tights", tiny_body(), frames=3)


def test_snarf_run_trains_checkpoints_and_resumes_exactly(snarf_subject, tmp_path):
    run = tmp_path / "runs" / "snarf"
    args = ["train", str(run), "--subjects", str(snarf_subject), "--method", "snarf", "--preset", "tiny",
            "--set", "snarf.steps=12", "--set", "checkpoint_every=6", "--no-progress", "--threads", "1"]
    assert main(args) == 0
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    assert cfg["method"] == "snarf" and cfg["snarf"]["steps"] == 12 and cfg["preset"] == "tiny"
    out = run / "snarf" / "tights"
    ckpts = sorted((out / "checkpoints").glob("step-*.pt"))
    assert [c.name for c in ckpts] == ["step-000000006.pt", "step-000000012.pt"]
    assert (out / "canonical.png").is_file() and (out / "loss.png").is_file()
    lines = (out / "log.jsonl").read_text().splitlines()
    assert [yaml.safe_load(x)["step"] for x in lines] == [5, 10, 12] and all(np.isfinite(yaml.safe_load(line)["loss"]) for line in lines)
    full = torch.load(ckpts[-1], weights_only=True)
    ckpts[-1].unlink()
    assert main(["train", str(run), "--resume", "--no-progress", "--threads", "1"]) == 0  # its own method
    again = torch.load(ckpts[-1], weights_only=True)
    for k in full["model"]:
        torch.testing.assert_close(again["model"][k], full["model"][k], rtol=0, atol=0)
    assert len((out / "log.jsonl").read_text().splitlines()) == 3
    assert main(args) == 2  # checkpoints there: --resume or --fresh


def test_snarf_settings_are_checked_before_any_work(snarf_subject, tmp_path, capsys):
    run = tmp_path / "runs" / "bad"
    assert main(["train", str(run), "--subjects", str(snarf_subject), "--method", "snarf", "--set",
                 "snarf.skin_width=0"]) == 2
    assert "snarf.skin_width 0" in capsys.readouterr().err
    assert main(["train", str(run), "--subjects", str(snarf_subject), "--method", "snarf", "--epochs", "3"]) == 2
    assert not run.exists()
    assert main(["train", str(run), "--method", "snarf", "--preset", "paper", "--print-config"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["snarf"]["steps"] == 100_000 and printed["snarf"]["leg_angle_deg"] == 30.0


def test_snarf_run_is_evaluated_as_a_table_row(tmp_path):
    """``fite evaluate`` of a SNARF run: its posed surfaces (posed-grid root finding and marching cubes)
    measured with the paper protocol beside the base (the posed body) and the naked body."""
    subject = write_closed_subject(tmp_path / "data" / "tights", tiny_body())
    run = tmp_path / "runs" / "snarf"
    assert main(["train", str(run), "--subjects", str(subject), "--method", "snarf", "--preset", "tiny",
                 "--set", "snarf.steps=10", "--no-progress", "--threads", "1"]) == 0
    assert main(["evaluate", str(run), "--split", "test", "--frames", "1", "--poisson-depth", "6", "--samples",
                 "3000", "--minimal-body", "--no-progress"]) == 0
    import json

    res = json.loads((run / "report" / "metrics_test.json").read_text())["subjects"]["tights"]
    assert res["num_frames"] == 1 and res["skipped"] == 0
    assert np.isfinite(res["mean_chamfer_x1e5"]) and res["mean_chamfer_x1e5"] > 0
    assert res["mean_base_chamfer_x1e5"] < 5  # the base is the posed body, and these scans are the body
    table = (run / "report" / "metrics_test.md").read_text()
    assert "snarf (avatar)" in table and "base (posed body at the points)" in table


def test_snarf_run_animates_through_the_api_and_the_command(tmp_path):
    """``fite animate`` and ``fite.load_run`` of a SNARF run: its posed surfaces' samples per frame."""
    import fite

    subject = write_closed_subject(tmp_path / "data" / "tights", tiny_body())
    run = tmp_path / "runs" / "snarf"
    assert main(["train", str(run), "--subjects", str(subject), "--method", "snarf", "--preset", "tiny",
                 "--set", "snarf.steps=4", "--set", "output_points=500", "--no-progress", "--threads", "1"]) == 0
    r = fite.load_run(run)
    assert r.method == "snarf" and r.subjects == ["tights"]
    anim = r.animate("tights", frames=1)
    assert anim.points.shape == (1, 500, 3) and np.isfinite(anim.points).all()
    np.testing.assert_allclose(np.linalg.norm(anim.normals, axis=-1), 1.0, atol=1e-5)
    out = tmp_path / "anim"
    assert main(["animate", str(run), "--subject", "tights", "--frames", "2", "--out", str(out), "--no-progress"]) == 0
    assert len(list(out.glob("frame-*.ply"))) == 2 and (out / "animation.gif").is_file()


def test_snarf_run_beside_a_fite_run_in_one_table(tmp_path):
    """``fite evaluate FITE_RUN SNARF_RUN``: one table, the base from the fite run (its template), a row
    per run and the snarf / fite ratio."""
    import json

    from fite import testing

    subject = write_closed_subject(tmp_path / "data" / "tights", testing.smpl_like_body())
    fite_run, snarf_run = tmp_path / "runs" / "fite", tmp_path / "runs" / "snarf"
    assert main(["train", str(fite_run), "--subjects", str(subject), "--config", testing.config_file("avatar"),
                 "--stand-in", "--no-progress", "--epochs", "1"]) == 0
    assert main(["train", str(snarf_run), "--subjects", str(subject), "--method", "snarf", "--preset", "tiny",
                 "--set", "snarf.steps=4", "--no-progress", "--threads", "1"]) == 0
    assert main(["evaluate", str(fite_run), str(snarf_run), "--split", "test", "--frames", "1", "--poisson-depth",
                 "6", "--samples", "3000", "--no-progress"]) == 0
    table = (fite_run / "report" / "metrics_test_compare.md").read_text()
    assert "snarf (runs/snarf)" in table and "fite (runs/fite)" in table and "LBS-posed template" in table
    res = json.loads((fite_run / "report" / "metrics_test_compare.json").read_text())
    assert res["settings"]["methods"] == ["fite", "snarf"]
    assert (fite_run / "report" / "errors_test_compare.png").is_file()
    assert main(["evaluate", str(fite_run), str(snarf_run), "--print-config"]) == 0
