"""Stage 1 observability: ``fite template --tensorboard`` scalars equal to ``log.jsonl``, ``loss.png``
redrawn at every checkpoint, a one-line error without the package."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from fite import cli, testing


@pytest.mark.slow  # a 6-step template, ~13 s
def test_tensorboard_scalars_and_loss_png_at_every_checkpoint(tmp_path, tiny, monkeypatch):
    pytest.importorskip("tensorboard", reason="the optional `tensorboard` package is not installed")
    import numpy as np
    from PIL import Image

    import fite.template.train as tr
    from fite._util.tensorboard import read_scalars

    drawn: list[int] = []
    real = tr.save_loss_curve

    def spy(path, losses) -> None:
        real(path, losses)
        with Image.open(path) as im:  # a whole PNG on disk at every redraw
            im.verify()
        drawn.append(len(losses))

    monkeypatch.setattr(tr, "save_loss_curve", spy)
    subject = testing.write_template_subject(tmp_path / "subj", tiny)
    assert cli.main(["template", str(subject), "--config", testing.config_file("template"), "--threads", "1",
                     "--no-progress", "--tensorboard"]) == 0
    run_dir = subject / "fite" / "template_run"
    assert drawn == [3, 6, 6]  # checkpoints at steps 3 and 6 (6 steps), then the end of training
    assert (run_dir / "loss.png").is_file()
    log = [json.loads(line) for line in (run_dir / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [2, 4, 6] and all("lr" in r for r in log)
    want: dict[str, dict[int, float]] = {}
    for rec in log:
        for key, value in rec.items():
            if key != "step":
                want.setdefault(key, {})[rec["step"]] = float(np.float32(value))
    assert read_scalars(run_dir / "tensorboard") == want


def test_missing_tensorboard_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "tensorboard", None)
    assert cli.main(["template", str(tmp_path / "no-subject"), "--config", testing.config_file("template"),
                     "--tensorboard"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install tensorboard" in err[0], err
    assert not Path(tmp_path / "no-subject").exists()
