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

__all__ = ["IMPLICIT_METHODS", "ImplicitMethod", "implicit_method", "run_method", "load_implicit_run",
           "save_method_config", "load_method_config", "train_each_outfit"]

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


def save_method_config(path: Path, method: str, cfg, facts: dict) -> None:
    """``config.yaml`` of an implicit baseline's run: the run facts, ``method: <method>`` and the settings
    (section ``<method>``)."""
    import yaml

    from fite._util.io import atomic_write
    from fite._util.settings import to_plain

    with atomic_write(path, "w") as f:
        yaml.safe_dump({**facts, "method": method, method: to_plain(cfg)}, f, sort_keys=False)


def load_method_config(path: Path, method: str, default) -> tuple[Any, dict] | None:
    """(settings over ``default``, validated; facts) of a run's ``config.yaml`` written by
    :func:`save_method_config`; None when the file is another method's."""
    from fite._util.settings import read_yaml_mapping, replace_from

    blob = read_yaml_mapping(path, "run settings")
    if blob.get("method") != method:
        return None
    cfg = replace_from(default, blob.pop(method, {}) or {}, where=str(path)).validate()
    blob.pop("method")
    return cfg, blob


def train_each_outfit(root: Path, method: str, run_kind: str, cfg, facts: dict,
                      train_subject: Callable[..., dict], describe: Callable[[Any], str],
                      summary: Callable[[dict], str], *, resume: bool, fresh: bool, progress: bool, echo,
                      device) -> dict:
    """Train every outfit of ``facts["subjects"]`` one after the other in ``root/<method>/<name>/`` with
    ``train_subject(subject, cfg, out_dir, seed=, resume=, progress=, device=)``; writes ``config.yaml``
    and ``report/train.json`` (what each outfit's training returned) and returns that report.
    ``describe(subject)`` and ``summary(result)`` are the lines printed before and after each outfit."""
    import json

    from fite._util.io import atomic_write
    from fite._util.owned import owned_folder
    from fite.data import Subject
    from fite.errors import DataError

    subjects = [Subject(p) for p in facts["subjects"]]
    names = [s.name for s in subjects]
    if len(set(names)) != len(names):
        raise DataError(f"--subjects: subject names must be unique; got {names}")
    with owned_folder(root, run_kind, legacy_marker="config.yaml", fresh=fresh):
        save_method_config(root / "config.yaml", method, cfg, facts)
        report = {}
        for s in subjects:
            echo(f"fite train: {describe(s)}")
            out = root / method / s.name
            report[s.name] = train_subject(s, cfg, out, seed=int(facts["seed"]), resume=resume, progress=progress,
                                           device=device)
            echo(f"fite train: {summary(report[s.name])} -> {out}")
        (root / "report").mkdir(parents=True, exist_ok=True)
        with atomic_write(root / "report" / "train.json", "w") as f:
            json.dump(report, f, indent=2)
    return report
