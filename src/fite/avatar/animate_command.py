"""``fite animate``: argparse entry points (the implementation is in :mod:`fite.avatar.commands`)."""

from __future__ import annotations

from fite.avatar.commands import ANIMATE_HELP as HELP
from fite.avatar.commands import animate_add_arguments as add_arguments
from fite.avatar.commands import animate_run as run

__all__ = ["HELP", "add_arguments", "run"]
