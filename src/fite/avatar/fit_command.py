"""``fite fit``: argparse entry points (the implementation is in :mod:`fite.avatar.commands`)."""

from __future__ import annotations

from fite.avatar.commands import FIT_HELP as HELP
from fite.avatar.commands import fit_add_arguments as add_arguments
from fite.avatar.commands import fit_run as run

__all__ = ["HELP", "add_arguments", "run"]
