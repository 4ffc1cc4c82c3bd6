"""What every importer shares: frame selection, train/test splits, closing meshes, and the subject writer.

An importer lists its source frames (:class:`SourceFrame`), builds the subject's body, and hands both
to :func:`write_subject` with a function that turns one source frame into a :class:`ScanFrame`. The
writer samples ``scan_pc``/``scan_n`` (method §1.4: one fixed point count for every frame), writes each
frame atomically, and records source, split, settings and per-frame facts in ``subject.json``. A
failing frame raises an error that names its source file; the frames written before it stay, and
``subject.json`` records the failure, so ``--resume`` can continue.
"""

from __future__ import annotations

import fnmatch
import json
import logging
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fite._util.owned import owned_folder, recorded
from fite.body import SkinnedBody
from fite.data.frame import ScanFrame, write_frame
from fite.data.importers._mesh import body_to_scan_mm, sample_points
from fite.data.subject import INFO_FILE, SPLITS, Subject
from fite.errors import ConfigError, DataError, FiteError

IMPORT_KIND = "imported subject"

log = logging.getLogger(__name__)

BODY_SCAN_WARN_MM = 50.0  # mean posed-body-to-scan distance above this suggests a wrong pose/transl


@dataclass(frozen=True)
class SourceFrame:
    """One frame of the source data.

    Attributes:
        name: the output frame name (file stem under train/ or test/), unique in the subject.
        path: the source file the frame comes from (named in every error).
        source_split: the split the source data puts it in ("train"/"test"), or None.
    """

    name: str
    path: Path
    source_split: str | None = None


@dataclass(frozen=True)
class SplitSpec:
    """How frames go to train and test (applied after ``--frames`` selection, in sorted order).

    Attributes:
        mode: "train" (everything to train), "source" (the source's own split, train where it has
            none), "every" (position i goes to test when (i + 1) % every == 0), "fraction" (the last
            round(fraction * N) frames go to test) or "lists" (names / glob patterns).
        every: k for "every".
        fraction: the test fraction for "fraction", in (0, 1).
        test: names or globs of test frames ("lists").
        train: names or globs of train frames ("lists"); when empty, every non-test frame is train,
            otherwise frames matching neither list are left out.
    """

    mode: str = "train"
    every: int = 0
    fraction: float = 0.0
    test: tuple[str, ...] = ()
    train: tuple[str, ...] = ()


@dataclass(frozen=True)
class ImportSettings:
    """Settings common to all importers (recorded in subject.json).

    Attributes:
        num_points: scan_pc/scan_n points per frame (method §1.4; POP's packed data uses 40000).
        seed: seed of the surface sampling; frame ``name`` uses ``default_rng([seed, crc32(name)])``.
        close: close open meshes with screened Poisson instead of refusing them.
        poisson_depth: octree depth of the Poisson reconstruction.
        resume: keep frames already written in the output folder and import only the others.
        overwrite: delete what earlier imports wrote into the output folder first (nothing else).
    """

    num_points: int = 40000
    seed: int = 0
    close: bool = False
    poisson_depth: int = 9
    resume: bool = False
    overwrite: bool = False


@dataclass(frozen=True)
class ImportResult:
    """What an import wrote.

    Attributes:
        root: the subject folder.
        splits: split -> frame names written (or kept, with resume).
        num_points: points per frame.
        seconds: wall time.
        skipped: frames kept from an earlier run (resume).
        closed_by_poisson: frames whose mesh Poisson closed.
        info: the subject.json contents.
    """

    root: Path
    splits: dict[str, list[str]]
    num_points: int
    seconds: float
    skipped: int = 0
    closed_by_poisson: int = 0
    info: dict = field(default_factory=dict)


DEFAULT_SPLIT = SplitSpec()
SOURCE_SPLIT = SplitSpec(mode="source")
DEFAULT_SETTINGS = ImportSettings()


# --------------------------------------------------------------------------- selection and splits
def parse_frames(text: str | None) -> slice | None:
    """``"N"`` (the first N frames) or ``"START:STOP:STEP"`` (a Python slice) -> slice."""
    if text is None:
        return None
    parts = text.split(":")
    try:
        if len(parts) == 1:
            n = int(parts[0])
            if n <= 0:
                raise ValueError(text)
            return slice(0, n)
        if len(parts) > 3:
            raise ValueError(text)
        vals = [int(p) if p.strip() else None for p in parts] + [None] * (3 - len(parts))
    except ValueError:
        raise ConfigError(
            f"--frames {text!r}: expected N (the first N frames) or START:STOP:STEP with integers"
        ) from None
    if vals[2] is not None and vals[2] <= 0:
        raise ConfigError(f"--frames {text!r}: STEP must be a positive integer")
    return slice(*vals)


def _name_list(text: str, where: str) -> tuple[str, ...]:
    if text.startswith("@"):
        path = Path(text[1:])
        if not path.is_file():
            raise ConfigError(f"{where}: list file {path} not found")
        items = [ln.strip() for ln in path.read_text().splitlines()]
        items = [i for i in items if i and not i.startswith("#")]
    else:
        items = [i.strip() for i in text.split(",") if i.strip()]
    if not items:
        raise ConfigError(f"{where}: the frame list is empty")
    return tuple(items)


def parse_split(text: str | None, *, test_every: int | None = None) -> SplitSpec:
    """``--split`` text (and ``--test-every``) -> SplitSpec.

    Accepted: ``train``, ``source``, a test fraction such as ``0.2``, or frame lists
    ``test=NAMES[;train=NAMES]`` where NAMES is ``a,b,c`` (names or glob patterns) or ``@FILE``
    (one per line).
    """
    if test_every is not None:
        if text is not None:
            raise ConfigError("give either --split or --test-every, not both")
        if test_every < 2:
            raise ConfigError(f"--test-every {test_every}: expected an integer >= 2")
        return SplitSpec(mode="every", every=int(test_every))
    if text is None or text in ("train", "source"):
        return SplitSpec(mode=text or "train")
    where = f"--split {text!r}"
    if "=" not in text:
        try:
            frac = float(text)
        except ValueError:
            raise ConfigError(
                f"{where}: expected train, source, a test fraction in (0, 1) or test=NAMES[;train=NAMES]"
            ) from None
        if not 0 < frac < 1:
            raise ConfigError(f"{where}: the test fraction must lie in (0, 1)")
        return SplitSpec(mode="fraction", fraction=frac)
    lists: dict[str, tuple[str, ...]] = {}
    for part in text.split(";"):
        key, _, value = part.partition("=")
        key = key.strip()
        if key not in SPLITS or key in lists:
            raise ConfigError(f"{where}: expected test=NAMES and optionally ;train=NAMES, got {part!r}")
        lists[key] = _name_list(value.strip(), where)
    if "test" not in lists:
        raise ConfigError(f"{where}: frame lists need test=NAMES (train=NAMES alone is ambiguous)")
    return SplitSpec(mode="lists", test=lists["test"], train=lists.get("train", ()))


def _matches(name: str, patterns: Sequence[str]) -> bool:
    return any(fnmatch.fnmatchcase(name, p) for p in patterns)


def assign_splits(frames: Sequence[SourceFrame], spec: SplitSpec) -> list[str | None]:
    """The split of each frame ("train", "test", or None = left out), in order."""
    n = len(frames)
    if spec.mode == "train":
        return ["train"] * n
    if spec.mode == "source":
        return [f.source_split if f.source_split in SPLITS else "train" for f in frames]
    if spec.mode == "every":
        return ["test" if (i + 1) % spec.every == 0 else "train" for i in range(n)]
    if spec.mode == "fraction":
        n_test = min(n - 1, max(1, round(spec.fraction * n))) if n > 1 else 0
        return ["train"] * (n - n_test) + ["test"] * n_test
    if spec.mode == "lists":
        out: list[str | None] = []
        for f in frames:
            if _matches(f.name, spec.test):
                out.append("test")
            elif not spec.train or _matches(f.name, spec.train):
                out.append("train")
            else:
                out.append(None)
        unmatched = [p for p in spec.test + spec.train if not any(fnmatch.fnmatchcase(f.name, p) for f in frames)]
        if unmatched:
            raise ConfigError(
                f"--split: {', '.join(unmatched[:5])} match(es) no frame; frames are named like "
                f"{', '.join(f.name for f in frames[:3])}"
            )
        return out
    raise ValueError(f"unknown split mode {spec.mode!r}")


def check_unique(frames: Sequence[SourceFrame]) -> None:
    seen: dict[str, Path] = {}
    for f in frames:
        if f.name in seen:
            raise DataError(f"{f.path}: frame name {f.name!r} is also used by {seen[f.name]}")
        seen[f.name] = f.path


def frame_rng(settings: ImportSettings, name: str) -> np.random.Generator:
    return np.random.default_rng([settings.seed, zlib.crc32(name.encode())])


# --------------------------------------------------------------------------- the writer
def _previous_records(out: Path) -> dict:
    """The per-frame records of an earlier (possibly killed) import into ``out``."""
    try:
        frames = json.loads((out / INFO_FILE).read_text(encoding="utf-8")).get("frames", {})
    except (OSError, ValueError, AttributeError):
        return {}
    return frames if isinstance(frames, dict) else {}


def _check_existing(out: Path, settings: ImportSettings) -> None:
    """An output that already holds frames needs --resume (continue) or --overwrite (start over)."""
    existing = [p for s in SPLITS for p in (out / s).glob("*.npz")] if out.is_dir() else []
    if existing and not (settings.resume or settings.overwrite):
        raise DataError(
            f"{out}: already holds {len(existing)} frame(s); use --resume to continue that import "
            "or --overwrite to replace it"
        )


def _frame_error(e: Exception, src: SourceFrame) -> FiteError:
    """A one-line error naming the source file of the failing frame."""
    if isinstance(e, FiteError):
        return e if str(src.path) in str(e) else type(e)(f"{src.path}: {e}")
    return DataError(f"{src.path}: frame {src.name!r} failed ({type(e).__name__}: {e})")


def write_subject(
    out: str | Path,
    body: SkinnedBody,
    frames: Sequence[SourceFrame],
    make_frame: Callable[[SourceFrame, np.random.Generator], tuple[ScanFrame, dict]],
    *,
    split: SplitSpec,
    settings: ImportSettings,
    source: dict,
    extra: dict | None = None,
    progress: bool = False,
) -> ImportResult:
    """Write ``body.npz``, one npz per frame and ``subject.json``.

    Args:
        out: the subject folder.
        body: the subject's body (its joint count must match every pose).
        frames: the source frames, already selected and sorted.
        make_frame: (source frame, rng) -> (ScanFrame with pose, transl, closed scan_v/scan_f and,
            optionally, scan_pc/scan_n; a dict of per-frame facts for subject.json). Points are
            sampled on the mesh when the frame has none.
        split: the train/test split.
        settings: the common settings.
        source: what the data came from (importer name, files, model), for subject.json.
        extra: more top-level subject.json entries (fit errors...).
        progress: show a tqdm bar on stderr.

    Raises:
        FiteError: naming the failing frame's source file; earlier frames stay written.
    """
    t0 = time.perf_counter()
    out = Path(out)
    if not frames:
        raise DataError(f"{out}: no frames to import (check the source folder and --frames)")
    check_unique(frames)
    assigned = assign_splits(frames, split)
    _check_existing(out, settings)
    with owned_folder(out, IMPORT_KIND, legacy_marker=INFO_FILE, fresh=settings.overwrite):
        mine = recorded(out)
        subject = Subject(out)
        previous = _previous_records(out) if settings.resume else {}
        body.save(out / "body.npz")
        run_flags = ("resume", "overwrite")  # how this run was started, not what the subject is
        info = {
            "source": source, "settings": {k: v for k, v in asdict(settings).items() if k not in run_flags},
            "split": asdict(split),
            "body_hash": body.hash, "num_points": settings.num_points, "complete": False,
            **(extra or {}),
        }
        from fite import __version__

        info["fite_version"] = __version__
        records: dict[str, dict] = {}
        splits: dict[str, list[str]] = {s: [] for s in SPLITS}
        skipped = closed = 0
        todo = [(src, s) for src, s in zip(frames, assigned, strict=True) if s is not None]
        bar = tqdm(todo, desc="import", unit="frame", file=sys.stderr, disable=not progress)
        for src, s in bar:
            dest = out / s / f"{src.name}.npz"
            other = out / ("test" if s == "train" else "train") / f"{src.name}.npz"
            if other.relative_to(out).as_posix() in mine:  # a resumed import with a new split moves the frame
                other.unlink(missing_ok=True)
            if settings.resume and dest.is_file():
                skipped += 1
                splits[s].append(src.name)
                before = previous.get(src.name)
                same = isinstance(before, dict) and before.get("source") == str(src.path) and before.get("split") == s
                records[src.name] = before if same else {"source": str(src.path), "split": s, "resumed": True}
                continue
            try:
                frame, record = make_frame(src, frame_rng(settings, src.name))
                _check_pose(frame, body, src)
                if frame.scan_pc is None:
                    pc, n = sample_points(frame.scan_v, frame.scan_f, settings, frame_rng(settings, src.name))
                    frame = ScanFrame(frame.pose, frame.transl, frame.scan_v, frame.scan_f, pc, n)
                dist = body_to_scan_mm(body, frame)
                records[src.name] = {"source": str(src.path), "split": s, "body_to_scan_mm": round(dist, 3),
                                     "scan_vertices": int(len(frame.scan_v)), **record}
                # the record lands before the frame: a killed import's resume finds every frame's facts
                info.update(frames=records, splits={**splits, s: [*splits[s], src.name]})
                subject.write_info(json_ready(info))
                write_frame(dest, frame)
            except Exception as e:
                records.pop(src.name, None)
                info.update(frames=records, splits=splits, error=str(_frame_error(e, src)))
                subject.write_info(json_ready(info))
                raise _frame_error(e, src) from e
            if dist > BODY_SCAN_WARN_MM:
                log.warning("%s: the posed body lies %.0f mm (mean) from the scan; check pose/transl",
                            src.path, dist)
            closed += bool(record.get("closed_by_poisson"))
            splits[s].append(src.name)
        left_out = [src.name for src, s in zip(frames, assigned, strict=True) if s is None]
        info.update(frames=records, splits=splits, left_out=left_out, complete=True)
        info.pop("error", None)
        subject.write_info(json_ready(info))
        return ImportResult(out, splits, settings.num_points, time.perf_counter() - t0, skipped,
                            closed, info)


def _check_pose(frame: ScanFrame, body: SkinnedBody, src: SourceFrame) -> None:
    J = body.num_joints
    if frame.pose.shape != (J, 3):
        raise DataError(
            f"{src.path}: field 'pose' has {frame.pose.shape[0]} joints; expected {J} (the body's "
            "joint count)"
        )
    if not (np.isfinite(frame.pose).all() and np.isfinite(frame.transl).all()):
        raise DataError(f"{src.path}: field 'pose' or 'transl' contains NaN or Inf")
    if frame.scan_v is None or frame.scan_f is None:
        raise ValueError("make_frame must return a mesh")


def summary_lines(result: ImportResult, what: str) -> list[str]:
    """The lines ``fite import`` prints at the end."""
    n = {s: len(v) for s, v in result.splits.items()}
    lines = [
        f"import   {what}",
        f"frames   train {n.get('train', 0)}, test {n.get('test', 0)}"
        + (f" ({result.skipped} kept from an earlier run)" if result.skipped else ""),
        f"points   {result.num_points} per frame",
    ]
    if result.closed_by_poisson:
        lines.append(f"closed   {result.closed_by_poisson} mesh(es) by Poisson")
    fit = result.info.get("fit")
    if fit:
        lines.append(
            f"fit      {fit['method']}: mean {fit['mean_mm']:.3f} mm, max {fit['max_mm']:.3f} mm "
            f"(worst frame {fit['worst_frame']})"
        )
    rate = sum(n.values()) / max(result.seconds, 1e-9)
    lines.append(f"time     {result.seconds:.1f} s ({rate:.2f} frames/s)")
    lines.append(f"saved    {result.root}")
    return lines


def json_ready(x):
    """numpy scalars/arrays -> plain Python for subject.json."""
    return json.loads(json.dumps(x, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))

