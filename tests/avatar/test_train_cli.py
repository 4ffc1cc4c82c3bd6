"""Resume bitwise equality, CLI end to end on tiny subjects, refusal of a mismatched template."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch

from fite import testing
from fite._util.owned import owned_folder, recorded
from fite.avatar import io
from fite.avatar.commands import animate as animate_command
from fite.avatar.commands import fit as fit_command
from fite.avatar.commands import train as train_command
from fite.avatar.train import load_frames, train_avatar
from fite.cli import _common_parser
from fite.data import Subject
from fite.errors import DataError
from fite.testing import avatar_config as tiny
from fite.testing import tiny_body


def _setup(paths, cfg):
    datas, frames = [], []
    for i, p in enumerate(paths):
        s = Subject(p)
        datas.append(io.subject_data(s.name, s.body, io.load_subject_template(s, cfg, stand_in=True),
                                     cfg))
        frames += load_frames(s, i, cfg)
    return datas, frames


def test_resume_is_bitwise_equal(tmp_path, tiny_subjects):
    import dataclasses

    cfg = dataclasses.replace(tiny(), epochs=3, checkpoint_every=2)  # 4 steps/epoch → 12 steps
    datas, frames = _setup(tiny_subjects, cfg)
    full = train_avatar(datas, frames, cfg, run_dir=tmp_path / "full", seed=3)
    # Killed at step 5 (after the step-4 checkpoint, before step 6), then resumed.
    part = train_avatar(datas, frames, cfg, run_dir=tmp_path / "part", seed=3, stop_after=5)
    assert part.step == 5 and io.latest_checkpoint(tmp_path / "part").name == "step-000000004.pt"
    res = train_avatar(datas, frames, cfg, run_dir=tmp_path / "part", seed=3, resume=True)
    assert res.step == full.step == 12
    for (k, a), (_, b) in zip(full.model.state_dict().items(), res.model.state_dict().items(),
                              strict=True):
        assert torch.equal(a, b), k
    assert torch.equal(full.features.g, res.features.g)
    lines = (tmp_path / "part" / "log.jsonl").read_text().splitlines()
    assert len(lines) == 12  # lines written after the checkpoint were dropped on resume
    # Training time sums over sessions: the step-4 checkpoint's seconds plus the resumed steps'.
    stored = io.load_checkpoint(tmp_path / "part" / "checkpoints" / "step-000000004.pt")["train_seconds"]
    assert 0 < stored < res.train_seconds
    again = train_avatar(datas, frames, cfg, run_dir=tmp_path / "full", seed=3, resume=True)  # done already
    assert again.step == 12 and again.train_seconds == pytest.approx(full.train_seconds)


def _run(mod, argv):
    p = argparse.ArgumentParser(parents=[_common_parser()])
    mod.add_arguments(p)
    return mod.run(p.parse_args(argv))


def test_cli_train_animate_fit_end_to_end(tmp_path, tiny_subjects, subject_factory):
    make_subject = subject_factory

    run = tmp_path / "runs" / "r"
    a, b = (str(p) for p in tiny_subjects)
    assert _run(train_command, [str(run), "--subjects", a, b, "--config", testing.config_file("avatar"), "--stand-in",
                                "--no-progress", "--epochs", "1"]) == 0
    assert (run / "config.yaml").is_file() and (run / "report" / "loss_curves.png").is_file()
    from fite.errors import ConfigError

    with pytest.raises(ConfigError, match=r"other settings \(epochs\)"):  # the file says 2 epochs, the run 1
        _run(train_command, [str(run), "--resume", "--config", testing.config_file("avatar"), "--no-progress"])
    assert _run(train_command, [str(run), "--resume", "--epochs", "2", "--no-progress"]) == 0
    assert io.latest_checkpoint(run).name == "step-000000008.pt"
    out = tmp_path / "anim"
    assert _run(animate_command, [str(run), "--subject", "a", "--out", str(out), "--no-progress"]) == 0
    x, n = io.read_points_ply(out / "frame-00000.ply")
    assert x.shape == (tiny().num_points, 3) and (out / "animation.gif").is_file()
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    new = make_subject(tmp_path / "data" / "c", Subject(a).body, seed=5, offset=0.02)
    assert _run(fit_command, [str(run), "--subject", str(new), "--scan", str(new / "train" / "0000.npz"),
                              "--stand-in", "--no-progress"]) == 0
    assert (run / "fits" / "c" / "features.pt").is_file()
    assert _run(animate_command, [str(run), "--subject", "c", "--out", str(tmp_path / "c"),
                                  "--no-progress", "--no-gif"]) == 0
    assert {"fits/c/features.pt", "fits/c/fit.json"} <= recorded(run)  # fit recorded its files

    from fite.avatar.commands import evaluate as evaluate_command
    from fite.avatar.run import RUN_KIND
    from fite.errors import ConfigError

    fit_argv = [str(run), "--subject", str(new), "--scan", str(new / "train" / "0000.npz"), "--stand-in",
                "--no-progress", "--no-animate", "--iterations", "1"]
    with owned_folder(run, RUN_KIND):  # another fite process holds the run: every writer into it refuses
        for mod, argv in ((fit_command, fit_argv),
                          (animate_command, [str(run), "--subject", "a", "--no-progress", "--no-gif"]),
                          (evaluate_command, [str(run), "--frames", "1", "--no-progress"])):
            with pytest.raises(ConfigError, match="in use by another fite process"):
                _run(mod, argv)
        # an animation written outside the run does not need the run's lock
        assert _run(animate_command, [str(run), "--subject", "a", "--out", str(tmp_path / "elsewhere"),
                                      "--no-progress", "--no-gif", "--frames", "1"]) == 0


def test_mismatched_template_is_refused(tmp_path, tiny_subjects):
    s = Subject(tiny_subjects[0])
    tpl = io.standin_template(tiny_body(), 500)  # made for another body
    with pytest.raises(DataError, match="body_hash"):
        io.subject_data(s.name, s.body, tpl, tiny())
    with pytest.raises(DataError, match="template"):
        io.load_subject_template(s, tiny())  # no stage-1 template on disk


def test_two_trainings_on_one_run_folder(tmp_path, tiny_subjects):
    from fite._util.owned import LOCK
    from fite.avatar.run import RUN_KIND
    from fite.errors import ConfigError

    run = tmp_path / "r"
    a, b = (str(p) for p in tiny_subjects)
    argv = [str(run), "--subjects", a, b, "--config", testing.config_file("avatar"), "--stand-in", "--epochs", "1", "--no-progress"]
    with owned_folder(run, RUN_KIND):  # another fite process is training here
        with pytest.raises(ConfigError, match="in use by another fite process"):
            _run(train_command, argv)
    assert not (run / LOCK).exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "log.jsonl").write_text("the user's log")
    with pytest.raises(ConfigError, match="fite did not write"):
        _run(train_command, [str(tmp_path / "mine"), *argv[1:]])
    assert (tmp_path / "mine" / "log.jsonl").read_text() == "the user's log"


def test_resume_with_other_networks_is_a_one_line_error(tmp_path, tiny_subjects, capsys):
    from fite import cli

    run = tmp_path / "r"
    a, b = (str(p) for p in tiny_subjects)
    assert cli.main(["train", str(run), "--subjects", a, b, "--config", testing.config_file("avatar"), "--stand-in", "--epochs", "1",
                     "--no-progress"]) == 0
    capsys.readouterr()
    assert cli.main(["train", str(run), "--resume", "--set", "nf=8", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not fit the configured networks" in err[0], err


def test_any_bytes_as_a_checkpoint_are_a_data_error(tmp_path):
    """Random bytes, truncations and bit flips of a real checkpoint load or raise DataError only."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    good = tmp_path / "good.pt"
    torch.save({"model": {"w": torch.zeros(3)}, "features": torch.zeros(1, 2, 3), "optimiser": {}, "step": 1,
                "seed": 0, "torch_rng": torch.get_rng_state(), "data_order": torch.arange(3), "subjects": ["a"],
                "config": "{}", "history": torch.zeros(0, 8)}, good)
    data = good.read_bytes()
    assert io.load_checkpoint(good)["step"] == 1

    @settings(max_examples=150, deadline=None)
    @given(st.one_of(st.binary(max_size=2000),
                     st.integers(0, len(data)).map(lambda n: data[:n]),
                     st.tuples(st.integers(0, len(data) - 1), st.integers(1, 255)).map(
                         lambda t: data[:t[0]] + bytes([data[t[0]] ^ t[1]]) + data[t[0] + 1:])))
    def check(blob: bytes) -> None:
        path = tmp_path / "c.pt"
        path.write_bytes(blob)
        try:
            io.load_checkpoint(path)
        except DataError:
            pass

    check()
