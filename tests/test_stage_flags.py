"""The flags every configurable command shares: accepted everywhere, one meaning, round trips."""

from __future__ import annotations

import argparse
import dataclasses

import pytest
import yaml

from fite import cli, testing
from fite._util.settings import parse_sets, replace_from, to_plain
from fite._util.stage_args import PRESET_NAMES, auto_preset, resolve_config
from fite.errors import ConfigError

CONFIG_FLAGS = ("--preset", "--config", "--set", "--print-config")
RUN_FLAGS = ("--fresh", "--resume")
COMMON_FLAGS = ("--device", "--seed", "--no-progress", "-v")

FLAG_TABLE = {
    # command: (settings flags, --fresh/--resume)
    "synth": ((), RUN_FLAGS),
    "import": ((), RUN_FLAGS),
    "skinning": (CONFIG_FLAGS, RUN_FLAGS),
    "template": (CONFIG_FLAGS, RUN_FLAGS),
    "train": (CONFIG_FLAGS, RUN_FLAGS),
    "animate": (("--config", "--set", "--print-config"), ()),
    "fit": (("--config", "--set", "--print-config"), ()),
    "evaluate": (("--config", "--set", "--print-config"), ()),
    "demo": (CONFIG_FLAGS, RUN_FLAGS),
}
"""What docs/configuration.md's table says: animate/fit/evaluate change only what a trained run allows
(no --preset), and they write outputs only (no checkpoints to resume)."""


def _flags(command: str) -> set[str]:
    parser = cli.build_parser(only=command)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    if command == "import":  # the flags live on each importer's parser
        sub = next(a for a in sub._actions if isinstance(a, argparse._SubParsersAction)).choices["scans"]
    return {s for a in sub._actions for s in a.option_strings}


@pytest.mark.parametrize("command", sorted(FLAG_TABLE))
def test_every_command_takes_the_flags_the_table_lists(command):
    settings, run = FLAG_TABLE[command]
    have = _flags(command)
    assert set(COMMON_FLAGS) <= have
    assert set(settings) <= have and set(run) <= have
    assert not (set(CONFIG_FLAGS) - set(settings)) & have, "a flag the table says is absent"


def test_one_preset_vocabulary_and_the_presets_fit_together():
    from fite.avatar.config import PRESETS as A
    from fite.config import PRESETS as F
    from fite.skinning.config import PRESETS as S
    from fite.template.config import PRESETS as T

    for presets in (A, F, S, T):
        assert tuple(presets) == PRESET_NAMES
    for name in PRESET_NAMES:
        tpl, av, sk = T[name](), A[name](), S[name]()
        assert tpl.num_points >= av.num_points, name  # a template of preset X feeds an avatar of preset X
        assert sk.leg_angle_deg == av.leg_angle_deg, name
        assert F[name]().template == tpl and F[name]().avatar == av and F[name]().skinning == sk


def test_auto_is_paper_on_a_gpu_and_cpu_small_elsewhere():
    assert auto_preset("cpu")[0] == "cpu-small"
    assert auto_preset("cuda:1")[0] == "paper"


def _args(**kw) -> argparse.Namespace:
    base = {"preset": None, "config": None, "set": [], "device": "cpu", "print_config": False}
    return argparse.Namespace(**{**base, **kw})


def test_preset_then_file_then_set_and_print_config_round_trips(tmp_path, capsys):
    from fite._util.stage_args import print_config
    from fite.template.config import PRESETS

    res = resolve_config(_args(preset="demo", set=["steps=7", "template.lr=2e-3"]), "template", PRESETS,
                         command="template")
    assert (res.cfg.steps, res.cfg.lr, res.cfg.width) == (7, 2e-3, PRESETS["demo"]().width)
    print_config(res, "template")
    path = tmp_path / "printed.yaml"
    path.write_text(capsys.readouterr().out)
    again = resolve_config(_args(config=path), "template", PRESETS, command="template")
    assert again.cfg == res.cfg and again.preset == "demo"
    with pytest.raises(ConfigError, match="takes template settings"):
        resolve_config(_args(set=["avatar.epochs=3"]), "template", PRESETS, command="template")


def test_a_whole_run_file_gives_each_stage_its_section(tmp_path):
    """What the demo hands its stages: editing the file's section changes what the stage runs."""
    from fite.avatar.config import PRESETS as A
    from fite.config import preset, to_dict
    from fite.template.config import PRESETS as T

    blob = to_dict(preset("tiny"))
    blob["template"]["steps"] = 11
    path = tmp_path / "demo.yaml"
    path.write_text(yaml.safe_dump(blob))
    assert resolve_config(_args(config=path), "template", T, command="template").cfg.steps == 11
    assert resolve_config(_args(config=path), "avatar", A, command="train").cfg == preset("tiny").avatar


def test_the_demo_passes_its_resolved_config_not_preset_names(tmp_path):
    from fite.config import preset
    from fite.demo.pipeline import stage_commands

    cmds = stage_commands(preset("tiny"), tmp_path)
    for stage in ("skinning", "template", "train"):
        for argv in cmds[stage]:
            assert "--preset" not in argv and argv[argv.index("--config") + 1] == str(tmp_path / "demo.yaml")


def test_one_boolean_reading_for_every_stage():
    from fite.avatar.config import AvatarConfig
    from fite.template.config import TemplateConfig

    for text, value in (("true", True), ("yes", True), ("1", True), ("off", False), ("no", False)):
        assert replace_from(TemplateConfig(), parse_sets([f"prune={text}"])).prune is value
        assert replace_from(AvatarConfig(), parse_sets([f"predeform={text}"])).predeform is value
    with pytest.raises(ConfigError, match="true or false"):
        replace_from(AvatarConfig(), {"predeform": 5})


def test_settings_survive_yaml_exactly():
    cfg = testing.template_config(hand_box=(0.2, 0.1, 0.05), init_joints=("pelvis",))
    back = replace_from(dataclasses.replace(cfg, width=1), yaml.safe_load(yaml.safe_dump(to_plain(cfg))))
    assert back == cfg


def _main(argv) -> tuple[int, str]:
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, err.getvalue()


def test_a_rerun_over_checkpoints_needs_resume_or_fresh(tmp_path, tiny):
    """Neither flag on a folder with checkpoints: refused before anything is read or written."""
    subject = testing.write_point_subject(tmp_path / "s", tiny)
    ckpt = subject / "fite" / "template_run" / "checkpoints" / "step-000000003.pt"
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"")
    code, err = _main(["template", str(subject), "--config", testing.config_file("template"), "--no-progress"])
    assert code == 2 and "--resume" in err and "--fresh" in err and "checkpoints" in err
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "step-000000004.pt").write_bytes(b"")
    code, err = _main(["train", str(run), "--subjects", str(subject), "--config", testing.config_file("avatar"),
                       "--stand-in", "--no-progress"])
    assert code == 2 and "--resume" in err and "--fresh" in err
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step-000000004.pt"]


def test_a_missing_config_file_is_one_line(tmp_path):
    code, err = _main(["train", str(tmp_path / "r"), "--subjects", str(tmp_path), "--config",
                       str(tmp_path / "missing.yaml")])
    assert code == 2 and err.count("\n") == 1 and "missing.yaml: file not found" in err


def test_demo_record_from_before_a_new_setting_still_resumes(tmp_path):
    import dataclasses

    import yaml

    from fite.config import preset, to_dict
    from fite.demo.pipeline import _check_settings
    from fite.errors import ConfigError

    cfg = preset("tiny")
    old = to_dict(cfg)
    del old["synth"]["physics"], old["synth"]["fabric"]  # a record written before these settings existed
    (tmp_path / "demo.yaml").write_text(yaml.safe_dump(old))
    _check_settings(cfg, tmp_path, False)  # absent and at their defaults: the same run
    on = dataclasses.replace(cfg, synth=dataclasses.replace(cfg.synth, physics=True))
    with pytest.raises(ConfigError, match="synth.physics"):
        _check_settings(on, tmp_path, False)
    old["synth"]["frames"] += 1
    (tmp_path / "demo.yaml").write_text(yaml.safe_dump(old))
    with pytest.raises(ConfigError, match="synth.frames"):
        _check_settings(cfg, tmp_path, False)
