"""Flags the commands on a trained run share: inference settings by ``--set``/``--config``, ``--print-config``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fite._util.settings import read_yaml_mapping, to_plain
from fite.avatar import config as C
from fite.errors import ConfigError


def add_run_settings_arguments(p: argparse.ArgumentParser, keys: tuple[str, ...]) -> None:
    """``--set``/``--config`` of the settings a trained run may change, and ``--print-config``."""
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help=f"change a setting the trained run allows ({', '.join(keys)}), e.g. novelty_gate=false")
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="YAML file of those settings (an 'avatar:' section or plain keys)")
    p.add_argument("--print-config", action="store_true",
                   help="print the run's settings with the changes applied, and exit")


def run_overrides(args: argparse.Namespace) -> list[str]:
    """The changes ``--config`` and ``--set`` ask of a trained run, as ``key=value`` (``--set`` last)."""
    items: list[str] = []
    if args.config is not None:
        blob = read_yaml_mapping(args.config, "avatar settings")
        section = blob.get("avatar", blob)
        if not isinstance(section, dict):
            raise ConfigError(f"{args.config}: 'avatar' is {type(section).__name__}; expected a mapping")
        for key, value in section.items():
            text = ",".join(map(str, value)) if isinstance(value, (list, tuple)) else value
            items.append(f"{key}={str(text).lower() if isinstance(value, bool) else text}")
    return items + list(args.set or ())


def print_run_config(cfg: C.AvatarConfig, facts: dict) -> int:
    """Print a trained run's settings as ``config.yaml`` holds them; 0."""
    import yaml

    sys.stdout.write(yaml.safe_dump({**facts, "avatar": to_plain(cfg)}, sort_keys=False))
    return 0
