"""Lazy re-exports for package ``__init__`` modules (PEP 562).

A package lists what it exports as ``name -> defining module``; the module is imported when the name is
first read (``fite.avatar.AvatarModel``, ``from fite.avatar import AvatarModel``). Importing one light
module of a package (a stage's config, a command's parser) therefore no longer loads torch, numba and
pymeshlab through the package's ``__init__``, which is what made every ``fite <cmd> --help`` take seconds.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(package: str, table: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: each name of ``table`` comes from its module on first
    use and is then cached on the package, so later reads are plain attribute lookups."""

    def __getattr__(name: str) -> Any:
        module = table.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(table))

    return __getattr__, __dir__
