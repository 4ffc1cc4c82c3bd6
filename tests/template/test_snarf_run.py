"""``fite train RUN --method snarf``: one SNARF per outfit in its run folder, checkpoints and resume."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml

from fite.cli import main
from fite.testing import tiny_body, write_template_subject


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
