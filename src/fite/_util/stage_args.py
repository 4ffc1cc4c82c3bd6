"""The flags every configurable command shares, with one meaning each.

``--preset auto|tiny|demo|cpu-small|paper``: the starting point (``auto``, the default: ``paper`` where
the device is a CUDA GPU, ``cpu-small`` elsewhere). ``--config FILE``: a YAML file over the preset
(either one stage's settings, or a whole-run file with one section per stage, as ``fite demo`` writes
and ``--print-config`` prints; a file's ``preset:`` is used when ``--preset`` is not given).
``--set KEY=VALUE``: one setting over both (``steps=100`` or ``template.steps=100``). ``--print-config``
prints the resolved settings as a file ``--config`` reads, and exits. ``--fresh`` starts over,
``--resume`` continues; a folder that holds checkpoints is refused without either.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Generic, TypeVar

from fite._util.settings import parse_sets, read_yaml_mapping, replace_from, to_plain
from fite.errors import ConfigError

__all__ = ["PRESET_NAMES", "SECTIONS", "add_config_arguments", "add_run_arguments", "auto_preset",
           "resolve_config", "Resolved", "print_config", "refuse_silent_rerun"]

T = TypeVar("T")

PRESET_NAMES = ("tiny", "demo", "cpu-small", "paper")
"""One vocabulary for every command: ``tiny`` the CI smoke run (minutes for the whole demo),
``demo`` the README's main job, ``cpu-small`` 2-core CPU quality, ``paper`` the published settings."""

SECTIONS = ("synth", "skinning", "template", "avatar", "evaluation")
"""Sections of a whole-run config file (``fite demo``'s ``demo.yaml``)."""


def add_config_arguments(p: argparse.ArgumentParser, section: str | None, *, default: str = "auto") -> None:
    """``--preset``, ``--config``, ``--set`` and ``--print-config`` for the settings ``section``
    (None: a whole-run config); ``default`` is the preset when neither ``--preset`` nor the file names one."""
    what = f"{section} settings" if section else "settings (one section per stage)"
    default_text = ("auto = paper on a CUDA device, cpu-small elsewhere" if default == "auto" else default)
    p.add_argument("--preset", choices=("auto", *PRESET_NAMES), default=None,
                   help="starting settings: tiny (CI smoke), demo, cpu-small, paper (published); default "
                        f"{default_text} (or the --config file's preset)")
    p.set_defaults(_default_preset=default)
    p.add_argument("--config", type=Path, metavar="FILE",
                   help=f"YAML file of {what} over the preset (e.g. what --print-config printed)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one setting, e.g. " + (f"--set {section}.<key>=VALUE or --set <key>=VALUE"
                                                        if section else "--set avatar.epochs=10")
                        + " (repeatable)")
    p.add_argument("--print-config", action="store_true",
                   help="print the resolved settings (a file --config reads) and exit")


def add_run_arguments(p: argparse.ArgumentParser, *, fresh: str, resume: str) -> None:
    """``--fresh`` and ``--resume`` (exclusive), with the command's own words for what each does."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--fresh", action="store_true", help=fresh)
    g.add_argument("--resume", action="store_true", help=resume)


def auto_preset(device: str) -> tuple[str, str]:
    """(preset, why) for ``--preset auto`` on ``device``."""
    if device.startswith("cuda"):
        return "paper", f"device {device}"
    if device == "auto":
        import torch

        if torch.cuda.is_available():
            return "paper", "a CUDA device is present"
        return "cpu-small", "no CUDA device"
    return "cpu-small", f"device {device}"


@dataclass(frozen=True)
class Resolved(Generic[T]):
    """A resolved config and where it came from (for the line the command prints at start)."""

    cfg: T
    preset: str
    source: str


def _section_of(blob: dict, section: str | None, where: str) -> dict:
    """The part of a YAML mapping (or of --set's nested mapping) that holds ``section``'s settings."""
    if section is None:
        return {k: v for k, v in blob.items() if k != "preset"}
    if section in blob:  # a whole-run file (or a run's config.yaml): the other sections are theirs
        own = blob[section]
        if own is None:
            return {}
        if not isinstance(own, dict):
            raise ConfigError(f"{where}: {section!r} is {type(own).__name__}; expected a mapping of settings")
        return own
    if any(k in SECTIONS for k in blob):
        return {}  # a whole-run file without this stage's section: the preset's settings
    return {k: v for k, v in blob.items() if k != "preset"}


def resolve_config(args: argparse.Namespace, section: str | None,
                   presets: Mapping[str, Callable[[], T]], *, command: str,
                   adjust: Callable[[T], T] | None = None) -> Resolved[T]:
    """The config of ``section`` from ``--preset``/``--config``/``--set`` (in that order), validated;
    ``adjust`` (e.g. a method's own constants) applies after the file and before ``--set``."""
    blob = read_yaml_mapping(args.config, "settings") if getattr(args, "config", None) else {}
    name, why = getattr(args, "preset", None), ""
    if name is None:
        name = blob.get("preset") or getattr(args, "_default_preset", "auto")
    if name == "auto":
        name, why = auto_preset(getattr(args, "device", "auto"))
        why = f"auto: {why}"
    if name not in presets:
        raise ConfigError(f"{getattr(args, 'config', None) or '--preset'}: preset {name!r}; expected "
                          f"one of {', '.join(presets)}")
    cfg = presets[name]()
    parts = [f"preset {name}" + (f" ({why})" if why else "")]
    if getattr(args, "config", None):
        cfg = replace_from(cfg, _section_of(blob, section, str(args.config)), where=str(args.config))
        parts.append(str(args.config))
    if adjust is not None:
        cfg = adjust(cfg)
    sets = parse_sets(getattr(args, "set", None))
    if sets:
        if section is not None:
            foreign = [k for k in sets if k in SECTIONS and k != section]
            if foreign:
                raise ConfigError(f"--set {foreign[0]}.…: `fite {command}` takes {section} settings "
                                  f"({section}.KEY=VALUE or KEY=VALUE)")
            sets = {**{k: v for k, v in sets.items() if k != section}, **sets.get(section, {})}
        cfg = replace_from(cfg, sets, where="--set")
        parts.append(f"{len(getattr(args, 'set', []))} --set")
    validate = getattr(cfg, "validate", None)
    if validate is not None:
        validate()
    return Resolved(cfg, name, " + ".join(parts))


def print_config(resolved: Resolved, section: str | None) -> None:
    """Print the resolved settings as YAML that ``--config`` reads back to the same config."""
    import yaml

    plain = to_plain(resolved.cfg)
    blob = {"preset": resolved.preset, **(plain if section is None else {section: plain})}
    sys.stdout.write(yaml.safe_dump(blob, sort_keys=False))


def refuse_silent_rerun(has_checkpoints: bool, args: argparse.Namespace, folder: Path) -> None:
    """A folder with checkpoints of an earlier run needs ``--resume`` or ``--fresh``: running over it
    silently would leave stale checkpoints beside the new ones."""
    if has_checkpoints and not (getattr(args, "fresh", False) or getattr(args, "resume", False)):
        raise ConfigError(f"{folder}: holds checkpoints of an earlier run; pass --resume to continue it "
                          "or --fresh to start over")
