"""Training observability: TensorBoard scalars equal to ``log.jsonl`` (resume included), a one-line error
without the package, and the loss curves redrawn at every checkpoint."""

from __future__ import annotations

import dataclasses
import io as pyio
import json
import sys
from pathlib import Path

import pytest

from fite import cli, testing
from fite.avatar import io
from fite.avatar.train import load_frames, train_avatar
from fite.data import Subject


def _log(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _assert_scalars_equal_log(tb_dir: Path, log: list[dict]) -> None:
    """Every number of every log line (but the step) is the scalar of its tag at that step, and no more."""
    import numpy as np

    from fite._util.tensorboard import read_scalars

    scalars = read_scalars(tb_dir)
    want: dict[str, dict[int, float]] = {}
    for rec in log:
        for key, value in rec.items():
            if key != "step":
                want.setdefault(key, {})[rec["step"]] = float(np.float32(value))  # TensorBoard stores float32
    assert {"total", "s2m", "lr", "lr_geomfeat"} <= set(want)
    assert scalars == want


def _subject(tmp_path, avatar_body) -> Path:
    return testing.write_point_subject(tmp_path / "data" / "a", avatar_body, num_train=4, num_test=1, seed=1,
                                       offset=0.01)


def _train_cli(run: Path, subject: Path, *extra: str) -> int:
    return cli.main(["train", str(run), "--subjects", str(subject), "--config", testing.config_file("avatar"),
                     "--stand-in", "--no-progress", "--epochs", "2", *extra])


def test_tensorboard_scalars_equal_the_log(tmp_path, avatar_body):
    pytest.importorskip("tensorboard", reason="the optional `tensorboard` package is not installed")
    run = tmp_path / "run"
    assert _train_cli(run, _subject(tmp_path, avatar_body), "--tensorboard") == 0
    log = _log(run / "log.jsonl")
    assert [r["step"] for r in log] == [1, 2, 3, 4]
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    _assert_scalars_equal_log(run / "tensorboard", log)


def test_a_resumed_run_purges_the_killed_runs_later_scalars(tmp_path, avatar_body):
    pytest.importorskip("tensorboard", reason="the optional `tensorboard` package is not installed")
    cfg = dataclasses.replace(testing.avatar_config(), epochs=3, checkpoint_every=2)  # 2 steps/epoch: 6 steps
    s = Subject(_subject(tmp_path, avatar_body))
    datas = [io.subject_data(s.name, s.body, io.load_subject_template(s, cfg, stand_in=True), cfg)]
    frames = load_frames(s, 0, cfg)
    run, tb = tmp_path / "run", tmp_path / "run" / "tensorboard"
    train_avatar(datas, frames, cfg, run_dir=run, seed=0, stop_after=3, tensorboard=tb)  # killed after step 3
    killed = _log(run / "log.jsonl")
    train_avatar(datas, frames, cfg, run_dir=run, seed=0, resume=True, tensorboard=tb)
    log = _log(run / "log.jsonl")
    assert [r["step"] for r in log] == [1, 2, 3, 4, 5, 6] and log[2]["elapsed_s"] != killed[2]["elapsed_s"]
    assert len(list(tb.glob("events.out.tfevents.*"))) == 2
    _assert_scalars_equal_log(tb, log)  # step 3 is the resumed run's, not the killed one's


def test_missing_tensorboard_is_one_line_before_any_work(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # `import tensorboard` raises ImportError
    assert _train_cli(tmp_path / "run", tmp_path / "no-subject", "--tensorboard") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--tensorboard" in err[0] and "pip install tensorboard" in err[0], err
    assert not (tmp_path / "run").exists()


def test_loss_curves_are_redrawn_at_every_checkpoint(tmp_path, avatar_body, monkeypatch):
    from PIL import Image

    import fite.avatar.run as run_module

    drawn: list[tuple[int, bytes]] = []
    real = run_module.save_loss_curves

    def spy(path, history) -> None:
        real(path, history)
        drawn.append((len(history), Path(path).read_bytes()))

    monkeypatch.setattr(run_module, "save_loss_curves", spy)
    run = tmp_path / "run"
    assert _train_cli(run, _subject(tmp_path, avatar_body)) == 0  # 4 steps, a checkpoint every 2
    assert [p.name for p in sorted((run / "checkpoints").glob("step-*.pt"))] == ["step-000000002.pt",
                                                                                "step-000000004.pt"]
    assert [n for n, _ in drawn] == [2, 4, 4]  # at each checkpoint, then once more at the end
    for _, png in drawn:
        with Image.open(pyio.BytesIO(png)) as im:
            assert im.format == "PNG" and im.size[0] > 100
            im.verify()
    assert drawn[0][1] != drawn[1][1]  # the second checkpoint's picture has two more steps
    assert (run / "report" / "loss_curves.png").read_bytes() == drawn[-1][1]
