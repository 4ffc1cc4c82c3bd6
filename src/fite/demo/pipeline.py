"""``fite demo``: the embedded default end to end, offline.

Anny adult body → three embedded outfits scanned on a procedural walk (interpolation split) plus a
squat (extrapolation test) → stage 0 (one skinning field, shared by the subjects: same body) → stage 1
(a template per outfit) → stage 2 (one avatar for all outfits) → animation → paper-protocol
evaluation → ``report/index.md``. Every stage runs its ``fite`` commands in one child process
(:mod:`fite.demo.stage`), so its memory is returned before the next starts and its peak RSS is
measured by the kernel (``os.wait4``). A finished stage leaves ``stages/<stage>.json`` (time, peak memory, the command lines);
re-running skips it, ``--fresh`` starts over.

Layout of ``runs/demo/``: ``demo.yaml`` (the resolved FiteConfig), ``data/<outfit>/`` (subjects, with
their ``fite/`` artefacts: skinning field, template), the avatar run itself (``config.yaml``,
``checkpoints/``, ``log.jsonl``, ``outputs/``), ``stages/`` and ``report/``.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from fite._util.io import atomic_write
from fite._util.owned import check_writable, inherit_env, owned_folder
from fite.config import STAGES, FiteConfig, preset, to_dict
from fite.errors import ConfigError, FiteError
from fite.motion.spec import is_motion_file, motion_label, motion_parts

log = logging.getLogger(__name__)

__all__ = ["StageRecord", "DemoResult", "run_demo", "stage_commands"]

CONFIG_FILE = "demo.yaml"
DEMO_KIND = "demo run"


class StageFailed(FiteError):
    """A stage's command exited with an error (its own message is on stderr above)."""


@dataclass
class StageRecord:
    """What one stage took (seconds, peak RSS in GB of its largest process) and ran."""

    name: str
    seconds: float
    peak_rss_gb: float
    commands: list[list[str]]
    skipped: bool = False


@dataclass
class DemoResult:
    root: Path
    stages: list[StageRecord] = field(default_factory=list)
    report: Path | None = None

    @property
    def total_seconds(self) -> float:
        return float(sum(s.seconds for s in self.stages))

    @property
    def peak_rss_gb(self) -> float:
        return max((s.peak_rss_gb for s in self.stages), default=0.0)


def _fite(*args) -> list[str]:
    """A ``fite`` command line (without the program name)."""
    return [str(a) for a in args]


def stage_commands(cfg: FiteConfig, root: Path, *, seed: int = 0, progress: bool = True,
                   device: str = "auto") -> dict[str, list[list[str]]]:
    """The ``fite`` command lines of every stage (the skinning copies and the report are done here). The
    configurable stages read their settings from the run's ``demo.yaml`` (``--config``): what the file
    says is what runs."""
    s, data, config = cfg.synth, root / "data", root / CONFIG_FILE
    quiet = [] if progress else ["--no-progress"]
    common = ["--seed", seed, "--device", device, *quiet]
    subjects = [data / o for o in s.outfits]
    ev = cfg.evaluation
    motion_npz = data / f"{motion_label(s.motion)}.npz"
    parts = motion_parts(s.motion)
    if len(parts) > 1:
        spec = "+".join(str(Path(p).resolve()) if is_motion_file(p) else p for p in parts)
        motion_cmd = _fite("motion", spec, "--seconds", s.seconds, "--body", data / "body.npz", "--out",
                           motion_npz, *common)
        synth_motion = ["--motion", spec, "--seconds", s.seconds]
    elif is_motion_file(s.motion):
        motion_cmd = _fite("motion", Path(s.motion).resolve(), "--body", data / "body.npz", "--out", motion_npz,
                           *common)
        synth_motion = ["--motion", Path(s.motion).resolve()]
    else:
        motion_cmd = _fite("motion", "--procedural", s.motion, "--seconds", s.seconds, "--body",
                           data / "body.npz", "--out", motion_npz, *common)
        synth_motion = ["--procedural", s.motion, "--seconds", s.seconds]
    evaluate = ["--poisson-depth", ev.poisson_depth, "--samples", ev.samples,
                *(["--frames", ev.frames] if ev.frames else []), "--minimal-body", *common]
    baseline_runs = [root / "baselines" / m for m in cfg.baselines]
    cmds: dict[str, list[list[str]]] = {
        "body": [_fite("body", "--out", data / "body.npz", *common),
                 _fite("render", data / "body.npz", "--views", "front,side", "--size", 320,
                       "--out", root / "report" / "body.png", *common),
                 motion_cmd],
        "synth": [_fite("synth", "--out", data / o, "--outfit", o, *synth_motion,
                        "--frames", s.frames, "--split", "interpolation",
                        "--every", s.every, "--test-motion", s.test_motion, "--test-frames", s.test_frames,
                        "--poisson-depth", s.poisson_depth, "--points", s.points, "--views", s.views,
                        "--pixel-mm", s.pixel_mm, "--workers", s.workers,
                        "--calibration", s.calibration,
                        *(["--physics", "--fabric", s.fabric] if s.physics else []),
                        *(["--test-keep", s.test_keep] if s.test_keep is not None else []), *common)
                  for o in s.outfits],
        "skinning": [_fite("skinning", subjects[0], "--config", config, "--resume", *common)],
        "template": [_fite("template", p, "--config", config, "--resume", *common) for p in subjects],
        "train": [_fite("train", root, "--subjects", *subjects, "--config", config, "--resume", *common)],
        "animate": [_fite("animate", root, "--subject", o, "--motion", motion_npz,
                          "--frames", 40, "--out", root / "outputs" / f"animate-{o}", *common)
                    for o in s.outfits],
        "evaluate": [_fite("evaluate", root, "--split", split, *evaluate) for split in ev.splits],
        "baselines": [_fite("train", run, "--subjects", *subjects, "--method", m, "--config", config, "--resume",
                            *common) for m, run in zip(cfg.baselines, baseline_runs, strict=True)]
        + ([_fite("evaluate", root, *baseline_runs, "--split", split, *evaluate) for split in ev.splits]
           if baseline_runs else []),
        "report": [],
    }
    return cmds


def _run_stage(cmds: list[list[str]], env: dict) -> float:
    """Run a stage's commands in one child process; returns the peak RSS (GB) of it and its children."""
    proc = subprocess.Popen([sys.executable, "-m", "fite.demo.stage", json.dumps(cmds)], env=env)
    try:
        _, status, usage = os.wait4(proc.pid, 0)
    except KeyboardInterrupt:
        proc.terminate()
        raise
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise StageFailed(f"a command of the stage ({', '.join(' '.join(c[:2]) for c in cmds)}) exited "
                          f"with status {proc.returncode}; re-run to continue from there")
    return usage.ru_maxrss / 1024**2  # KiB → GB


def _share_skinning(cfg: FiteConfig, root: Path) -> None:
    """Copy the first subject's skinning field to the others: one solve per body (same body hash)."""
    from fite.data import Subject
    from fite.skinning.io import copy_field

    first = Subject(root / "data" / cfg.synth.outfits[0])
    for o in cfg.synth.outfits[1:]:
        other = Subject(root / "data" / o)
        if other.body.hash != first.body.hash:
            raise ConfigError(f"{other.body_path}: body hash {other.body.hash} differs from "
                              f"{first.body_path} ({first.body.hash}); expected one body for every outfit")
        copy_field(first.skinning_path, other.artefact_dir)


def _differences(old, new, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two plain configs."""
    if isinstance(old, dict) and isinstance(new, dict):
        return [d for k in sorted(set(old) | set(new)) for d in _differences(old.get(k), new.get(k), f"{prefix}{k}.")]
    return [] if old == new else [prefix.rstrip(".")]


_MISSING = object()


def _lookup(record: dict, dotted: str):
    """The value at a dotted key of a plain config, or ``_MISSING``."""
    for part in dotted.split("."):
        if not isinstance(record, dict) or part not in record:
            return _MISSING
        record = record[part]
    return record


def _check_settings(cfg: FiteConfig, root: Path, fresh: bool) -> None:
    """Continuing a run needs the settings it was started with; ``fresh`` starts over instead."""
    import yaml

    record = root / CONFIG_FILE
    if fresh or not record.is_file():
        return
    try:
        old = yaml.safe_load(record.read_text())
    except yaml.YAMLError as e:
        raise ConfigError(f"{record}: not YAML ({type(e).__name__}); use --fresh to start over") from e
    if not isinstance(old, dict):
        raise ConfigError(f"{record}: not a fite demo record; use --fresh to start over")
    if old.get("preset") != cfg.preset:
        raise ConfigError(f"{record}: made with preset {old.get('preset')!r}, not {cfg.preset!r}; "
                          "use --fresh to start over")
    new, defaults = to_dict(cfg), to_dict(preset(cfg.preset))
    changed = [k for k in _differences(old, new)  # a setting added since the record, at its default, is no change
               if not (_lookup(old, k) is _MISSING and _lookup(new, k) == _lookup(defaults, k))]
    if changed:
        shown = ", ".join(changed[:4]) + (f" and {len(changed) - 4} more" if len(changed) > 4 else "")
        raise ConfigError(f"{record}: made with other settings ({shown}); use --fresh to start over "
                          f"with these, or --config {record} to continue")


def _write_record(cfg: FiteConfig, root: Path) -> None:
    import yaml

    with atomic_write(root / CONFIG_FILE, "w") as f:
        yaml.safe_dump(to_dict(cfg), f, sort_keys=False)


def run_demo(cfg: FiteConfig, root: str | os.PathLike, *, seed: int = 0, fresh: bool = False,
             progress: bool = True, stop_after: str | None = None, device: str = "auto",
             echo: Callable[[str], None] = log.info) -> DemoResult:
    """Run (or finish) the demo in ``root``; returns per-stage times and peak memory.

    ``echo`` receives one line per stage start and end (the command prints them).

    Raises:
        ConfigError: ``root`` belongs to something else or to another preset (without ``fresh``).
        StageFailed: a stage's command failed (finished stages stay; a re-run continues there).
    """
    cfg.validate()
    root = Path(root)
    if stop_after is not None and stop_after not in STAGES:
        raise ConfigError(f"--stop-after {stop_after!r}: expected one of {', '.join(STAGES)}")
    check_writable(root, DEMO_KIND, legacy_marker=CONFIG_FILE)
    _check_settings(cfg, root, fresh)
    with owned_folder(root, DEMO_KIND, legacy_marker=CONFIG_FILE, fresh=fresh):
        return _run_stages(cfg, root, seed=seed, progress=progress, stop_after=stop_after, device=device,
                           echo=echo)


def _run_stages(cfg: FiteConfig, root: Path, *, seed: int, progress: bool, stop_after: str | None,
                device: str, echo: Callable[[str], None]) -> DemoResult:
    from fite.demo.report import write_report

    _write_record(cfg, root)
    (root / "stages").mkdir(exist_ok=True)
    (root / "report").mkdir(exist_ok=True)
    commands = stage_commands(cfg, root, seed=seed, progress=progress, device=device)
    env = inherit_env({**os.environ, "PYTHONUNBUFFERED": "1"}, root)
    result = DemoResult(root)
    for name in STAGES:
        if name == "baselines" and not cfg.baselines:
            continue
        marker = root / "stages" / f"{name}.json"
        if marker.is_file():
            rec = StageRecord(**{**json.loads(marker.read_text()), "skipped": True})
            result.stages.append(rec)
            echo(f"fite demo: {name}: done before ({rec.seconds / 60:.1f} min); skipped")
        else:
            echo(f"fite demo: {name} …")
            t0 = time.perf_counter()
            peak = _run_stage(commands[name], env) if commands[name] else 0.0
            if name == "skinning":
                _share_skinning(cfg, root)
            if name == "report":
                result.report = write_report(cfg, root, result.stages)
            rec = StageRecord(name, time.perf_counter() - t0, peak, [["fite", *c] for c in commands[name]])
            with atomic_write(marker, "w") as f:
                json.dump({k: v for k, v in rec.__dict__.items() if k != "skipped"}, f, indent=1)
            result.stages.append(rec)
            budget = cfg.budget_minutes.get(name)
            echo(f"fite demo: {name}: {rec.seconds / 60:.2f} min" + (f" (budget {budget:g})" if budget else "")
                 + f", peak RSS {peak:.2f} GB")
        if name == stop_after:
            break
    if result.report is None and (root / "report" / "index.md").is_file():
        result.report = root / "report" / "index.md"
    return result
