"""Fault injection: SIGKILL fite's resumable commands at random points, resume, compare with a clean run.

    python benchmarks/kill_resume.py [--commands synth,import,skinning,template,train,fit,demo]
                                     [--kills 5] [--seed 0] [--out DIR] [--control] [--in-write]

For each command: build tiny inputs once, run the command uninterrupted (the reference, timed), then
``--kills`` times start it as a subprocess (``python -m fite ...``, its own session, so the demo's
stage children die with it), SIGKILL the whole process group after a delay drawn uniformly within
the reference's wall time (seeded), and re-run it with its resume flag until it exits 0. The final
artefacts are compared with the reference's: checkpoints and ``.pt`` tensors with ``torch.equal``
(``torch.load(weights_only=True)``), npz arrays with ``np.array_equal``, PLY files byte for byte.
A trial also fails when a ``*.tmp`` file, a ``.fite-lock`` or a ``.fite-owned.pending`` sidecar is
left, or when fite's manifest (``.fite-owned``) records other paths than the reference's. JSON,
YAML, logs and pictures are compared too, but a difference there is a note (timings live there).
``--in-write`` adds two kills per command, the moment the temp file of an atomic write appears: one
inside fite's manifest write, one inside a write of the data (a checkpoint, a frame, a field), to see
whether the next run resumes and cleans the temp file up (reported in a table of its own).

Children run with ``OMP_NUM_THREADS=1`` (and ``--threads 1`` where a command has it): fixed thread
counts make a resumed run reproduce the uninterrupted one bit for bit. The tests in
``tests/test_kill_resume.py`` drive the same functions.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

LOCK, MANIFEST, PENDING = ".fite-lock", ".fite-owned", ".fite-owned.pending"
EXACT_SUFFIXES = (".pt", ".npz", ".ply", ".obj")  # must match the reference bit for bit
VOLATILE = re.compile(r"(seconds|elapsed|_s$|^s$|time|timings|peak_rss|date|fps_s|total_s|duration)",
                      re.IGNORECASE)
"""Keys of JSON records and npz provenance strings that hold timings (never compared)."""
SYNTH_TINY = ["--poisson-depth", "6", "--points", "2000", "--views", "12", "--pixel-mm", "9",
              "--procedural", "walk", "--seconds", "1", "--fps", "10"]


# --------------------------------------------------------------------------------- tiny inputs
def _tiny_template_subject(root: Path) -> None:
    """``root/tsubj``: the 6-joint test body, its 32³ skinning field and 3 posed closed scans."""
    from fite.testing import tiny_body, write_template_subject

    write_template_subject(root / "tsubj", tiny_body())

def _test_config(section: str) -> str:
    """The tests' small settings of ``section`` as a ``--config`` file (the presets are minutes long)."""
    from fite import testing

    return testing.config_file(section)



def _point_subject(root: Path, body, *, seed: int, offset: float) -> Path:
    """A stage-2 subject of 600-point frames, as the avatar tests make them."""
    from fite.testing import write_point_subject

    return write_point_subject(root, body, seed=seed, offset=offset)


def _avatar_subjects(root: Path) -> None:
    from fite.testing import smpl_like_body

    body = smpl_like_body()
    _point_subject(root / "a", body, seed=1, offset=0.01)
    _point_subject(root / "b", body, seed=2, offset=0.03)


def _fit_inputs(root: Path) -> None:
    """Two subjects, a run trained on them for one epoch, and a new outfit ``c`` to fit."""
    from fite.testing import smpl_like_body

    _avatar_subjects(root)
    _point_subject(root / "c", smpl_like_body(), seed=5, offset=0.02)
    res = run_fite(["train", str(root / "run"), "--subjects", str(root / "a"), str(root / "b"),
                    "--config", _test_config("avatar"), "--stand-in", "--threads", "1", "--epochs", "1", "--no-progress"],
                   cwd=root)
    if res.rc != 0:
        raise RuntimeError(f"preparing the fit inputs: fite train exited {res.rc}: {res.stderr[-2000:]}")


def _scan_folder(root: Path) -> None:
    """``root/scans``: 8 posed smpl-like meshes (every other one open, so ``--close`` runs Poisson)
    with pose files, and ``root/body.npz``."""
    import torch
    import trimesh

    from fite.testing import random_pose, smpl_like_body

    body = smpl_like_body()
    src = root / "scans"
    src.mkdir(parents=True)
    rng = np.random.default_rng(0)
    f = body.faces.numpy()
    for i in range(8):
        pose = random_pose(body.num_joints, scale=0.3, rng=rng).reshape(-1, 3).numpy()
        pose[0] = 0
        transl = rng.uniform(-0.2, 0.2, 3)
        v = body.posed_vertices(torch.from_numpy(pose), torch.from_numpy(transl)).numpy()
        trimesh.Trimesh(v, f[1:] if i % 2 else f, process=False).export(src / f"frame{i}.ply")
        np.savez(src / f"frame{i}.npz", pose=pose.reshape(-1), transl=transl)
    body.save(root / "body.npz")


def _body_only(root: Path) -> None:
    from fite.testing import smpl_like_body

    (root / "subj").mkdir(parents=True)
    smpl_like_body().save(root / "subj" / "body.npz")


# --------------------------------------------------------------------------------- the commands
@dataclasses.dataclass(frozen=True)
class Case:
    """One resumable command: how to make its inputs, run it, continue it and find its artefacts.

    Paths are given the trial folder ``d`` (a fresh copy of the prepared inputs)."""

    name: str
    prepare: Callable[[Path], None]
    command: Callable[[Path], list[str]]
    resume: Callable[[Path], list[str]]
    outputs: Callable[[Path], list[Path]]
    """Folders whose files are compared with the reference's."""
    resumed_marker: str | None = None
    """Text the resumed run prints (stderr or stdout) when it continued from saved state."""
    checkpoints: str | None = None
    """Glob (relative to the trial folder) of the checkpoints the command writes."""


def _template_argv(d: Path, steps: int = 40) -> list[str]:
    return ["template", str(d / "tsubj"), "--config", _test_config("template"), "--threads", "1", "--steps", str(steps),
            "--set", "lr=1e-4", "--set", "checkpoint_every=4", "--no-progress", "--seed", "0"]


def _train_argv(d: Path, epochs: int = 2) -> list[str]:
    return ["train", str(d / "run"), "--subjects", str(d / "a"), str(d / "b"), "--config", _test_config("avatar"),
            "--stand-in", "--threads", "1", "--epochs", str(epochs), "--no-progress", "--seed", "0"]


def _synth_argv(d: Path) -> list[str]:
    return ["synth", "--out", str(d / "subj"), "--outfit", "tights", "--frames", "3", "--workers", "1",
            *SYNTH_TINY, "--no-progress", "--seed", "0"]


def _import_argv(d: Path) -> list[str]:
    return ["import", "scans", str(d / "scans"), "--body", str(d / "body.npz"), "--out", str(d / "subj"),
            "--num-points", "2000", "--close", "--poisson-depth", "6", "--no-progress"]


def _skinning_argv(d: Path) -> list[str]:
    return ["skinning", str(d / "subj"), "--resolution", "64", "--no-progress", "--seed", "0"]


def _fit_argv(d: Path) -> list[str]:
    return ["fit", str(d / "run"), "--subject", str(d / "c"), "--scan", str(d / "c" / "train" / "0000.npz"),
            "--stand-in", "--iterations", "20", "--no-progress", "--seed", "0"]


def _demo_argv(d: Path) -> list[str]:
    return ["demo", "--preset", "tiny", "--out", str(d / "demo"), "--stop-after", "synth", "--no-progress",
            "--seed", "0"]


def template_case(steps: int = 40) -> Case:
    """``fite template`` on the tiny subject, ``steps`` steps with a checkpoint every 4."""
    return Case("template", _tiny_template_subject, lambda d: _template_argv(d, steps),
                lambda d: [*_template_argv(d, steps), "--resume"], lambda d: [d / "tsubj" / "fite"],
                resumed_marker="resumed from", checkpoints="tsubj/fite/template_run/checkpoints/step-*.pt")


def train_case(epochs: int = 2) -> Case:
    """``fite train`` on two tiny point subjects (stand-in templates), 4 steps an epoch, a checkpoint
    every 2."""
    return Case("train", _avatar_subjects, lambda d: _train_argv(d, epochs),
                lambda d: [*_train_argv(d, epochs), "--resume"], lambda d: [d / "run"],
                resumed_marker="resumed from", checkpoints="run/checkpoints/step-*.pt")


CASES: dict[str, Case] = {c.name: c for c in (
    Case("synth", lambda r: None, _synth_argv, _synth_argv, lambda d: [d / "subj"]),
    Case("import", _scan_folder, _import_argv, lambda d: [*_import_argv(d), "--resume"],
         lambda d: [d / "subj"], resumed_marker="kept from an earlier run"),
    Case("skinning", _body_only, _skinning_argv, _skinning_argv, lambda d: [d / "subj" / "fite"]),
    template_case(),
    train_case(),
    Case("fit", _fit_inputs, _fit_argv, _fit_argv, lambda d: [d / "run" / "fits"]),
    Case("demo", lambda r: None, _demo_argv, _demo_argv, lambda d: [d / "demo"],
         resumed_marker="done before"),
)}


# --------------------------------------------------------------------------------- running fite
def child_env() -> dict[str, str]:
    """The environment of every fite child: one BLAS/OpenMP thread, no folders inherited from a
    parent fite process, unbuffered output."""
    env = {k: v for k, v in os.environ.items() if k != "FITE_INHERITED_FOLDERS"}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return env


@dataclasses.dataclass
class RunResult:
    """One finished (or killed) fite process."""

    rc: int
    wall_s: float
    stdout: str
    stderr: str
    killed: bool = False
    kill_s: float | None = None
    """Seconds after the start when the SIGKILL was sent."""


def _popen(argv: list[str], cwd: Path, log: Path) -> tuple[subprocess.Popen, Path, Path]:
    out, err = log.with_suffix(".out"), log.with_suffix(".err")
    with open(out, "w") as fo, open(err, "w") as fe:
        proc = subprocess.Popen([sys.executable, "-m", "fite", *argv], cwd=cwd, env=child_env(), stdout=fo,
                                stderr=fe, start_new_session=True)  # its own process group: killpg
    return proc, out, err


def run_fite(argv: list[str], *, cwd: Path, timeout: float = 1800.0, log: Path | None = None) -> RunResult:
    """Run ``python -m fite argv`` to completion; stdout/stderr go through files (no pipe stalls)."""
    log = log or Path(tempfile.mkdtemp(prefix="fite-kr-log-")) / "run"
    t0 = time.perf_counter()
    proc, out, err = _popen(argv, cwd, log)
    try:
        rc = proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        raise
    return RunResult(rc, time.perf_counter() - t0, out.read_text(errors="replace"), err.read_text(errors="replace"))


def run_and_kill(argv: list[str], *, cwd: Path, delay: float, log: Path,
                 trigger: Callable[[], bool] | None = None, poll_s: float = 0.02,
                 timeout: float = 1800.0) -> RunResult:
    """Start fite and SIGKILL its process group ``delay`` seconds later, or, with ``trigger``, as soon
    as ``trigger()`` is true (polled every ``poll_s``) and ``delay`` seconds have passed. ``killed`` is
    false when the process had already exited by then."""
    t0 = time.perf_counter()
    proc, out, err = _popen(argv, cwd, log)
    killed, kill_s = False, None  # stay so when the process exits before the kill point
    while proc.poll() is None:
        now = time.perf_counter() - t0
        if now >= delay and (trigger is None or trigger()):
            kill_s = time.perf_counter() - t0
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            killed = proc.wait() == -signal.SIGKILL
            break
        if now > timeout:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            raise TimeoutError(f"fite {' '.join(argv[:2])}: no exit within {timeout:.0f} s")
        time.sleep(poll_s)
    # The group's other members (the demo's stage process, synth workers) die with it; wait for them
    # so that nothing still writes while the snapshot and the resume run look at the folder.
    _wait_group_gone(proc.pid)
    return RunResult(proc.returncode, time.perf_counter() - t0, out.read_text(errors="replace"),
                     err.read_text(errors="replace"), killed, kill_s)


def _wait_group_gone(pgid: int, timeout: float = 30.0) -> None:
    """Wait until no process of group ``pgid`` is left (a killed group's children are reaped by init)."""
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        except PermissionError:
            pass
        with contextlib.suppress(ProcessLookupError):
            os.killpg(pgid, signal.SIGKILL)
        time.sleep(0.05)


# --------------------------------------------------------------------------------- comparing
def _files(root: Path) -> Iterator[Path]:
    for dirpath, _, filenames in os.walk(root):
        for name in filenames:
            yield Path(dirpath) / name


def leftovers(roots: list[Path]) -> list[str]:
    """Temp files, locks and manifest sidecars left under ``roots`` (none must survive a finished run)."""
    bad = []
    for root in roots:
        for p in _files(root):
            if p.name.endswith(".tmp") or p.name in (LOCK, PENDING):
                bad.append(str(p))
    return bad


def _normalise(text: str, root: Path) -> str:
    return text.replace(str(root.resolve()), "<root>").replace(str(root), "<root>")


def _flatten(x, prefix: str = "") -> Iterator[tuple[str, object]]:
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _flatten(v, f"{prefix}/{k}")
    elif isinstance(x, (list, tuple)):
        for i, v in enumerate(x):
            yield from _flatten(v, f"{prefix}[{i}]")
    else:
        yield prefix, x


def _array_diff(a: np.ndarray, b: np.ndarray) -> float:
    """0.0 when bitwise equal (NaNs in the same places count as equal), else the max abs difference
    (inf for other shapes, dtypes or values that are not numbers)."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return math.inf
    if a.dtype.kind in "fc":
        if np.array_equal(a, b, equal_nan=True):
            return 0.0
        d = np.abs(a.astype(np.complex128 if a.dtype.kind == "c" else np.float64) - b)
        d = np.where(np.isnan(a) & np.isnan(b), 0.0, d)
        return float(np.nanmax(d)) if not np.isnan(d).all() else math.inf
    if np.array_equal(a, b):
        return 0.0
    if a.dtype.kind in "iub":
        return float(np.abs(a.astype(np.float64) - b.astype(np.float64)).max())
    return math.inf


def _value_diff(a, b) -> float:
    import torch

    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        if not (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)):
            return math.inf
        if a.shape == b.shape and a.dtype == b.dtype and torch.equal(a, b):
            return 0.0
        if a.dtype == torch.bfloat16:
            a, b = a.float(), b.float()
        return _array_diff(a.detach().cpu().numpy(), b.detach().cpu().numpy())
    if isinstance(a, float) and isinstance(b, float):
        return 0.0 if a == b or (math.isnan(a) and math.isnan(b)) else abs(a - b)
    return 0.0 if a == b else math.inf


def compare_pt(ref: Path, got: Path, ref_root: Path, got_root: Path) -> tuple[float, list[str]]:
    """Max abs difference over every tensor and value of two ``.pt`` files, and the keys that differ."""
    import torch

    a = dict(_flatten(torch.load(ref, map_location="cpu", weights_only=True)))
    b = dict(_flatten(torch.load(got, map_location="cpu", weights_only=True)))
    if a.keys() != b.keys():
        return math.inf, [f"keys {sorted(a.keys() ^ b.keys())[:5]}"]
    worst, bad = 0.0, []
    for k in a:
        va, vb = a[k], b[k]
        if isinstance(va, float | int) and VOLATILE.search(str(k).rsplit("/", 1)[-1]):
            continue  # a wall time stored beside the state (train_seconds)
        if isinstance(va, str) and isinstance(vb, str):
            va, vb = _normalise(va, ref_root), _normalise(vb, got_root)
        d = _value_diff(va, vb)
        if d:
            worst = max(worst, d)
            bad.append(k)
    return worst, bad


def compare_npz(ref: Path, got: Path, ref_root: Path, got_root: Path) -> tuple[float, list[str]]:
    """Max abs difference over the arrays of two npz files (timing provenance strings excluded)."""
    with np.load(ref, allow_pickle=False) as za, np.load(got, allow_pickle=False) as zb:
        if set(za.files) != set(zb.files):
            return math.inf, [f"keys {sorted(set(za.files) ^ set(zb.files))[:5]}"]
        worst, bad = 0.0, []
        for k in za.files:
            if VOLATILE.search(k):
                continue
            a, b = za[k], zb[k]
            if a.dtype.kind == "U" and b.dtype.kind == "U" and a.ndim == 0:
                ta, tb = _normalise(str(a), ref_root), _normalise(str(b), got_root)
                d = 0.0 if _json_or_text(ta) == _json_or_text(tb) else math.inf
            else:
                d = _array_diff(a, b)
            if d:
                worst = max(worst, d)
                bad.append(k)
        return worst, bad


def _json_or_text(text: str):
    """A provenance string: its JSON without timings when it is JSON, else the text itself."""
    try:
        return _json_without_timings(json.loads(text))
    except ValueError:
        return text


def _json_without_timings(x):
    if isinstance(x, dict):
        return {k: _json_without_timings(v) for k, v in x.items() if not VOLATILE.search(str(k))}
    if isinstance(x, list):
        return [_json_without_timings(v) for v in x]
    return x


def _text_differs(ref: Path, got: Path, ref_root: Path, got_root: Path) -> str | None:
    """Why two JSON/YAML/log files differ once timings and the trial folder are taken out (None: same)."""
    a = _normalise(ref.read_text(errors="replace"), ref_root)
    b = _normalise(got.read_text(errors="replace"), got_root)
    if ref.suffix == ".json":
        ja, jb = (_json_without_timings(json.loads(t)) for t in (a, b))
        if ja == jb:
            return None
        fa, fb = dict(_flatten(ja)), dict(_flatten(jb))
        keys = sorted(k for k in fa.keys() | fb.keys() if fa.get(k, "<absent>") != fb.get(k, "<absent>"))
        return f"{len(keys)} entries differ, e.g. {', '.join(keys[:3])}"
    if ref.suffix == ".jsonl":
        sa = [json.loads(ln).get("step") for ln in a.splitlines() if ln.strip()]
        sb = [json.loads(ln).get("step") for ln in b.splitlines() if ln.strip()]
        if sa != sb:
            return f"logged steps differ ({len(sa)} lines in the reference, {len(sb)} here)"
        la = [_json_without_timings(json.loads(ln)) for ln in a.splitlines() if ln.strip()]
        lb = [_json_without_timings(json.loads(ln)) for ln in b.splitlines() if ln.strip()]
        return None if la == lb else "logged values differ"
    if ref.suffix in (".yaml", ".md", ".txt"):
        strip = re.compile(r"\d+(\.\d+)?\s*(s|min|GB)\b")
        return None if strip.sub("", a) == strip.sub("", b) else "text differs"
    return None if ref.read_bytes() == got.read_bytes() else "bytes differ"


@dataclasses.dataclass
class Comparison:
    """A trial's final artefacts against the reference's."""

    max_diff: float = 0.0
    compared: int = 0
    failures: list[str] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)

    @property
    def bitwise(self) -> bool:
        return self.max_diff == 0.0 and not self.failures


def _manifest(root: Path) -> set[str] | None:
    p = root / MANIFEST
    if not p.is_file():
        return None
    lines = p.read_text().splitlines()
    return {ln for ln in lines[1:] if ln and not ln.startswith("{")}


def compare_outputs(ref_dir: Path, got_dir: Path, case: Case) -> Comparison:
    """Compare every file under the case's output folders of two trial folders."""
    cmp = Comparison()
    for ref_out, got_out in zip(case.outputs(ref_dir), case.outputs(got_dir), strict=True):
        if not got_out.is_dir():
            cmp.failures.append(f"{got_out}: missing")
            continue
        ref_files = {p.relative_to(ref_out).as_posix() for p in _files(ref_out)}
        got_files = {p.relative_to(got_out).as_posix() for p in _files(got_out)}
        for rel in sorted(ref_files - got_files):
            (cmp.failures if rel.endswith(EXACT_SUFFIXES) else cmp.notes).append(f"{rel}: missing")
        for rel in sorted(got_files - ref_files):
            cmp.notes.append(f"{rel}: not in the reference")
        for dirpath, _, filenames in os.walk(ref_out):
            if MANIFEST in filenames:
                sub = Path(dirpath).relative_to(ref_out)
                a, b = _manifest(ref_out / sub), _manifest(got_out / sub)
                if a != b:
                    extra = sorted((b or set()) - (a or set()))[:3]
                    lost = sorted((a or set()) - (b or set()))[:3]
                    cmp.failures.append(f"{(sub / MANIFEST).as_posix()}: records other paths "
                                        f"(missing {lost}, extra {extra})")
        for rel in sorted(ref_files & got_files):
            a, b = ref_out / rel, got_out / rel
            if a.name in (MANIFEST, LOCK, PENDING) or a.name.endswith(".tmp"):
                continue
            if a.suffix == ".pt":
                d, keys = compare_pt(a, b, ref_dir, got_dir)
            elif a.suffix == ".npz":
                d, keys = compare_npz(a, b, ref_dir, got_dir)
            elif a.suffix in (".ply", ".obj"):
                same = a.read_bytes() == b.read_bytes()
                d, keys = (0.0, []) if same else (math.inf, ["bytes"])
            else:
                why = _text_differs(a, b, ref_dir, got_dir)
                if why:
                    cmp.notes.append(f"{rel}: {why}")
                continue
            cmp.compared += 1
            if d:
                cmp.max_diff = max(cmp.max_diff, d)
                cmp.failures.append(f"{rel}: max |diff| {d:.3g} in {', '.join(keys[:4])}")
    for p in leftovers(case.outputs(got_dir)):
        cmp.failures.append(f"left behind: {p}")
    return cmp


# --------------------------------------------------------------------------------- trials
@dataclasses.dataclass
class KillTrial:
    """One kill point: where it landed, how the resume went, and the comparison."""

    folder: Path
    delay_s: float
    killed_at_s: float
    """When the SIGKILL was sent (or, not killed, when the process exited by itself)."""
    killed: bool
    at_kill: str
    resume_runs: int
    resumed_ok: bool
    resumed_from_state: bool
    comparison: Comparison
    resume_s: float


def _state_at_kill(d: Path, case: Case) -> str:
    """What a killed run left: files, checkpoints, a stale lock, temp files."""
    files = [p for out in case.outputs(d) if out.exists() for p in _files(out)]
    parts = [f"{sum(not p.name.startswith('.') for p in files)} files"]
    if case.checkpoints:
        parts.append(f"{len(list(d.glob(case.checkpoints)))} checkpoints")
    locks = [p for p in files if p.name == LOCK]
    if locks:
        parts.append(f"stale lock{'s' if len(locks) > 1 else ''} {len(locks)}")
    tmps = [p for p in files if p.name.endswith(".tmp")]
    if tmps:
        parts.append(f"{len(tmps)} temp file(s)")
    return ", ".join(parts)


def prepare_case(case: Case, work: Path) -> Path:
    """The case's inputs under ``work/<name>/inputs`` (made once, copied into every trial folder)."""
    inputs = work / case.name / "inputs"
    if not (inputs / ".ready").is_file():
        shutil.rmtree(inputs, ignore_errors=True)
        inputs.mkdir(parents=True)
        case.prepare(inputs)
        (inputs / ".ready").write_text("ok")
    return inputs


def _trial_dir(work: Path, case: Case, label: str) -> Path:
    d = work / case.name / label
    shutil.rmtree(d, ignore_errors=True)
    shutil.copytree(work / case.name / "inputs", d, symlinks=True)
    (d / ".ready").unlink()
    return d


def _rewrite_paths(d: Path, inputs: Path) -> None:
    """A prepared run records its subjects' absolute paths; point them at this trial's copies."""
    cfg = d / "run" / "config.yaml"
    if cfg.is_file():
        cfg.write_text(cfg.read_text().replace(str(inputs), str(d)))


def reference_run(case: Case, work: Path, label: str = "ref") -> tuple[Path, RunResult]:
    """The uninterrupted run (timed) in ``work/<name>/<label>``."""
    inputs = prepare_case(case, work)
    d = _trial_dir(work, case, label)
    _rewrite_paths(d, inputs)
    res = run_fite(case.command(d), cwd=d, log=d.parent / f"{label}.log")
    if res.rc != 0:
        raise RuntimeError(f"{case.name}: the reference run exited {res.rc}:\n{res.stderr[-3000:]}")
    return d, res


def kill_trial(case: Case, work: Path, ref_dir: Path | Callable[[], Path], k: int | str, delay: float, *,
               trigger: Callable[[Path], bool] | None = None, poll_s: float = 0.02,
               max_resumes: int = 3) -> KillTrial:
    """Start the command, SIGKILL it after ``delay`` s (or at ``trigger``), re-run the resume command
    until it exits 0 (at most ``max_resumes`` times), then compare with ``ref_dir`` (or with the folder
    ``ref_dir()`` returns then: a reference run alongside, in another thread)."""
    inputs = prepare_case(case, work)
    d = _trial_dir(work, case, f"kill-{k}")
    _rewrite_paths(d, inputs)
    logs = d.parent
    first = run_and_kill(case.command(d), cwd=d, delay=delay, log=logs / f"kill-{k}.log",
                         trigger=None if trigger is None else (lambda: trigger(d)), poll_s=poll_s)
    at_kill = _state_at_kill(d, case) if first.killed else f"finished first (rc {first.rc})"
    runs, ok, from_state, t0 = 0, False, False, time.perf_counter()
    while runs < max_resumes:
        runs += 1
        res = run_fite(case.resume(d), cwd=d, log=logs / f"kill-{k}-resume-{runs}.log")
        if case.resumed_marker and case.resumed_marker in res.stderr + res.stdout:
            from_state = True
        if res.rc == 0:
            ok = True
            break
    resume_s = time.perf_counter() - t0
    ref = ref_dir() if callable(ref_dir) else ref_dir
    if ok:
        cmp = compare_outputs(ref, d, case)
    else:
        last = (res.stderr.strip().splitlines() or [f"exit {res.rc}"])[-1]
        cmp = Comparison(math.inf, failures=[f"resume never exited 0 ({last})",
                                             *(f"left behind: {p}" for p in leftovers(case.outputs(d)))])
    return KillTrial(d, delay, first.kill_s if first.killed else first.wall_s, first.killed, at_kill, runs, ok, from_state, cmp, resume_s)


def kill_delays(case: Case, seed: int, kills: int, ref_wall_s: float) -> list[float]:
    """``kills`` delays uniform in [0, reference wall time), seeded by (seed, command name)."""
    rng = np.random.default_rng([seed, zlib.crc32(case.name.encode())])
    return sorted(float(x) for x in rng.uniform(0.0, ref_wall_s, kills))


@dataclasses.dataclass
class CaseReport:
    name: str
    ref_wall_s: float
    trials: list[KillTrial]
    control: Comparison | None = None
    in_write: dict[str, KillTrial] = dataclasses.field(default_factory=dict)
    """Kills inside a write, by what was being written (``WRITE_KILLS``)."""

    @property
    def resumed_ok(self) -> int:
        return sum(t.resumed_ok and not t.comparison.failures for t in self.trials)

    @property
    def max_diff(self) -> float:
        return max((t.comparison.max_diff for t in self.trials), default=0.0)


MANIFEST_TEMP = f".{MANIFEST}."
"""How the temp files of fite's manifest and its sidecar begin (``..fite-owned.fite-<host>-<pid>-<random>.tmp``)."""


def temp_file_appeared(case: Case, *, manifest: bool | None = None) -> Callable[[Path], bool]:
    """A trigger: an atomic write's temp file (``.<name>.fite-<host>-<pid>-<random>.tmp``) exists under the outputs,
    i.e. the process is inside a write; ``manifest`` True/False: only fite's manifest writes / only the
    others (checkpoints, frames, fields...)."""
    def wanted(n: str) -> bool:
        if not (n.startswith(".") and n.endswith(".tmp")):
            return False
        return manifest is None or n.startswith(MANIFEST_TEMP) == manifest

    def trigger(d: Path) -> bool:
        for out in case.outputs(d):
            for _, _, names in os.walk(out):
                if any(wanted(n) for n in names):
                    return True
        return False
    return trigger


WRITE_KILLS = {"manifest": True, "data": False}
"""The kills inside a write of ``--in-write``: in fite's manifest write, in a write of the data."""


def _echo_trial(echo: Callable[[str], None], label: str, t: KillTrial) -> None:
    c = t.comparison
    verdict = "bitwise" if c.max_diff == 0.0 else f"max |diff| {c.max_diff:.3g}"
    echo(f"   kill {label}: {'killed' if t.killed else 'not killed'} at {t.killed_at_s:6.2f} s ({t.at_kill}); "
         f"{t.resume_runs} resume run(s) {'ok' if t.resumed_ok else 'FAILED'}"
         f"{' from saved state' if t.resumed_from_state else ''} in {t.resume_s:.1f} s; "
         f"{c.compared} files compared: {verdict}")
    for line in c.failures:
        echo(f"      FAIL {line}")
    for line in c.notes[:6]:
        echo(f"      note {line}")
    if len(c.notes) > 6:
        echo(f"      note ... {len(c.notes) - 6} more")


def run_case(case: Case, work: Path, *, kills: int, seed: int, control: bool = False, in_write: bool = False,
             echo: Callable[[str], None] = print) -> CaseReport:
    """Reference, optional second clean run (the determinism floor), then ``kills`` kill points; with
    ``in_write`` two more kills, the moment a temp file of fite's manifest, and then of its data,
    appears (kept apart in ``CaseReport.in_write``)."""
    ref_dir, ref = reference_run(case, work)
    echo(f"## {case.name}: reference {ref.wall_s:.1f} s  (fite {' '.join(case.command(ref_dir))})")
    ctrl = None
    if control:
        ctrl_dir, _ = reference_run(case, work, "control")
        ctrl = compare_outputs(ref_dir, ctrl_dir, case)
        echo(f"   control (second clean run): max |diff| {ctrl.max_diff:.3g}, {ctrl.compared} files; "
             f"{'; '.join(ctrl.failures[:3]) or 'bitwise'}")
    delays = kill_delays(case, seed, kills, ref.wall_s)
    echo(f"   kill delays (s): {', '.join(f'{x:.2f}' for x in delays)}")
    report = CaseReport(case.name, ref.wall_s, [], ctrl)
    for k, delay in enumerate(delays):
        report.trials.append(kill_trial(case, work, ref_dir, k, delay))
        _echo_trial(echo, str(k), report.trials[-1])
    for what, manifest in WRITE_KILLS.items() if in_write else ():
        t = kill_trial(case, work, ref_dir, f"in-{what}-write", 0.0,
                       trigger=temp_file_appeared(case, manifest=manifest), poll_s=0.0005)
        report.in_write[what] = t
        _echo_trial(echo, f"in a {what} write", t)
    return report


def table(reports: list[CaseReport]) -> str:
    """The markdown summary: command | kill points tried | resumed OK | max difference | reference wall s."""
    lines = ["| command | kill points tried | resumed OK | max difference | reference wall s |",
             "|---|---|---|---|---|"]
    for r in reports:
        mid = sum(t.killed for t in r.trials)
        tried = f"{len(r.trials)} ({mid} mid-run)" if mid != len(r.trials) else str(len(r.trials))
        d = r.max_diff
        diff = "0 (bitwise)" if d == 0.0 else f"{d:.3g}"
        lines.append(f"| {r.name} | {tried} | {r.resumed_ok}/{len(r.trials)} | {diff} | {r.ref_wall_s:.1f} |")
    writes = [(r.name, what, t) for r in reports for what, t in r.in_write.items()]
    if writes:
        lines += ["", "| command | killed inside a write of | resumed OK | temp files left behind |",
                  "|---|---|---|---|"]
        for name, what, t in writes:
            left = [f.rsplit("/", 1)[-1] for f in t.comparison.failures if f.startswith("left behind: ")]
            other = [f for f in t.comparison.failures if not f.startswith("left behind: ")]
            how = "yes" if t.resumed_ok and not other else f"NO: {'; '.join(other)[:160]}"
            where = t.at_kill if t.killed else "never (no such write; ran to the end)"
            lines.append(f"| {name} | {what} ({where}) | {how} | {', '.join(left) or 'none'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--commands", default=",".join(CASES), help=f"comma-separated subset of {','.join(CASES)}")
    p.add_argument("--kills", type=int, default=5, help="kill points per command (default 5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the kill delays (default 0)")
    p.add_argument("--out", type=Path, help="work folder (default: a new temporary folder)")
    p.add_argument("--control", action="store_true",
                   help="also compare a second uninterrupted run with the reference (determinism floor)")
    p.add_argument("--in-write", action="store_true",
                   help="also kill each command once inside an atomic write (when its temp file appears)")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.commands.split(",") if n.strip()]
    unknown = [n for n in names if n not in CASES]
    if unknown:
        p.error(f"--commands: unknown {', '.join(unknown)}; expected some of {', '.join(CASES)}")
    work = (args.out or Path(tempfile.mkdtemp(prefix="fite-kill-resume-"))).resolve()
    work.mkdir(parents=True, exist_ok=True)
    print(f"# fite kill/resume: {args.kills} kill point(s) per command, seed {args.seed}, work folder {work}")
    reports, t0 = [], time.perf_counter()
    for name in names:
        reports.append(run_case(CASES[name], work, kills=args.kills, seed=args.seed, control=args.control,
                                in_write=args.in_write))
        sys.stdout.flush()
    print()
    print(table(reports))
    print(f"\n# total {time.perf_counter() - t0:.0f} s")
    bad = [r.name for r in reports if r.resumed_ok != len(r.trials)]
    if bad:
        print(f"# FAILED: {', '.join(bad)}")
    left = sorted({f"{r.name} ({what})" for r in reports for what, t in r.in_write.items()
                   if t.comparison.failures})
    if left:
        print(f"# killed inside a write, then not resumed or not cleaned up: {', '.join(left)}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
