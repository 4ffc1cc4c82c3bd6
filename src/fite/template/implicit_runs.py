"""The implicit-surface baselines as runs, by method name: SNARF (:mod:`fite.template.snarf_run`) and
SCANimate (:mod:`fite.template.scanimate_run`). Both keep one model per outfit under
``RUN/<method>/<subject>/`` and say ``method: <name>`` in ``RUN/config.yaml``; the commands and the API
reach them through :func:`implicit_method` and :func:`run_method` instead of asking each module in turn.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["IMPLICIT_METHODS", "ImplicitMethod", "implicit_method", "run_method", "load_implicit_run"]

IMPLICIT_METHODS = ("snarf", "scanimate")
"""The ``--method`` names of the implicit baselines (their base output is the posed body)."""


@dataclass(frozen=True)
class ImplicitMethod:
    """What the commands need of one implicit baseline: its preset table, its ``config.yaml`` reader
    (``(settings, facts)`` or None for another method's file), its trainer and its loader."""

    name: str
    label: str
    presets: dict[str, Callable[[], Any]]
    load_config: Callable[[Path], tuple[Any, dict] | None]
    train_run: Callable[..., dict]
    load_run: Callable[..., tuple]

    def checkpoints(self, root: Path) -> list[Path]:
        """The per-outfit checkpoints of a run folder of this method."""
        return sorted((Path(root) / self.name).glob("*/checkpoints/step-*.pt"))


def implicit_method(name: str) -> ImplicitMethod:
    """The baseline called ``name`` (one of :data:`IMPLICIT_METHODS`)."""
    if name not in IMPLICIT_METHODS:
        raise KeyError(f"{name}: not an implicit baseline; expected one of {', '.join(IMPLICIT_METHODS)}")
    mod = importlib.import_module(f"fite.template.{name}_run")
    return ImplicitMethod(name, {"snarf": "SNARF", "scanimate": "SCANimate"}[name], mod.PRESETS,
                          getattr(mod, f"load_{name}_config"), getattr(mod, f"train_{name}_run"),
                          getattr(mod, f"load_{name}_run"))


def run_method(root: str | Path) -> str | None:
    """The implicit baseline whose run ``root`` holds (from its ``config.yaml``), or None (fite, POP, or no
    run there)."""
    from fite._util.settings import read_yaml_mapping

    config = Path(root) / "config.yaml"
    if not config.is_file():
        return None
    method = read_yaml_mapping(config, "run settings").get("method")
    return method if method in IMPLICIT_METHODS else None


def load_implicit_run(root: str | Path, *, device="cpu") -> tuple | None:
    """``load_<method>_run`` of the run at ``root`` when it holds an implicit baseline, else None."""
    method = run_method(root)
    return None if method is None else implicit_method(method).load_run(Path(root), device=device)
