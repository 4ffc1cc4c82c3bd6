"""``fite skinning`` end to end on a tiny subject folder."""

from __future__ import annotations

import argparse

import pytest

from fite.cli import _common_parser
from fite.skinning import commands
from fite.skinning.io import load_skinning_field


def _run(args: list[str]) -> int:
    p = argparse.ArgumentParser(parents=[_common_parser()])
    commands.add_arguments(p)
    return commands.run(p.parse_args(args + ["--no-progress"]))


@pytest.mark.slow
def test_cli_end_to_end(tmp_path, tiny, capsys):
    root = tmp_path / "subj"
    root.mkdir()
    tiny.save(root / "body.npz")
    assert _run([str(root), "--resolution", "32"]) == 0
    out = capsys.readouterr().out
    assert "surface error" in out and "peak RSS" in out
    art = root / "fite"
    for name in ("skinning.npz", "skinning_front.png", "skinning_side.png"):
        assert (art / name).is_file()
    field = load_skinning_field(art / "skinning.npz", body=tiny, leg_angle_deg=15.0)
    assert field.resolution == 32 and field.num_joints == tiny.num_joints
    assert _run([str(root), "--resolution", "32"]) == 0
    assert "up to date" in capsys.readouterr().out
    assert _run([str(root), "--resolution", "32", "--fresh"]) == 0
    assert "surface error" in capsys.readouterr().out
    assert _run([str(root), "--resolution", "32", "--gradient-estimator", "fite"]) == 0
    assert "surface error" in capsys.readouterr().out  # other settings: solved again


def test_preset_sets_the_resolution(tmp_path, tiny, capsys):
    root = tmp_path / "subj"
    root.mkdir()
    tiny.save(root / "body.npz")
    assert _run([str(root), "--preset", "tiny"]) == 0  # tiny preset: 32³
    field = load_skinning_field(root / "fite" / "skinning.npz", body=tiny, leg_angle_deg=15.0)
    assert field.resolution == 32
    capsys.readouterr()
    assert _run([str(root), "--resolution", "32"]) == 0  # the same settings: up to date
    assert "up to date" in capsys.readouterr().out
