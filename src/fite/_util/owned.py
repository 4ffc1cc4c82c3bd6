"""Folders fite writes into: a lock against a second process, and a manifest of what fite wrote.

``--fresh`` and ``--overwrite`` must delete what fite made and nothing a user put beside it, and a
folder fite did not make must not be written into at all. :func:`owned_folder` wraps one command's
writes into a folder: it refuses a non-empty folder without fite's manifest (unless it carries the
marker file an older fite left, whose files are then never deleted), takes ``.fite-lock`` (the owner's
pid and host; a lock whose process is gone is taken over), and records in ``.fite-owned`` every path
that appeared during the block. The set of paths present at the start is kept in a sidecar until the
block ends, so a command killed half-way has its files recorded by the next command on the folder.
:func:`remove_owned` deletes exactly the recorded files (and the recorded folders left empty). Taking a
folder also removes the temp files of writers that died before renaming them.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
from collections.abc import Iterable, Iterator
from pathlib import Path

from fite._util.io import atomic_write, pid_alive, remove_stale_temps
from fite.errors import ConfigError, DataError

__all__ = ["MANIFEST", "LOCK", "INHERIT_ENV", "owned_folder", "remove_owned", "recorded", "check_writable", "folder_kind",
           "inherit_env"]

MANIFEST = ".fite-owned"
LOCK = ".fite-lock"
INHERIT_ENV = "FITE_INHERITED_FOLDERS"
"""Folders a parent fite process holds for its child commands (``os.pathsep``-separated)."""
_PENDING = ".fite-owned.pending"
_INTERNAL = {LOCK, _PENDING}


def _listing(root: Path) -> set[str]:
    """Every file and folder under ``root`` as a relative posix path (lock and sidecar excluded)."""
    out: set[str] = set()
    for dirpath, dirnames, filenames in os.walk(root):
        rel = Path(dirpath).relative_to(root)
        for name in dirnames:
            out.add((rel / name).as_posix() + "/")
        for name in filenames:
            if name in _INTERNAL or (name.startswith(".") and name.endswith(".tmp")):
                continue
            out.add((rel / name).as_posix())
    return out


def _read_manifest(root: Path) -> tuple[dict, set[str]]:
    path = root / MANIFEST
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
        head = json.loads(lines[0]) if lines else None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"{path}: not a fite manifest ({type(e).__name__}); the folder's owner is unknown") from e
    if not isinstance(head, dict) or "kind" not in head:
        raise DataError(f"{path}: not a fite manifest (first line has no 'kind')")
    return head, {ln for ln in lines[1:] if ln and not ln.startswith("{")}


def recorded(root: str | os.PathLike) -> set[str]:
    """The relative paths fite recorded as written under ``root`` (empty when it has no manifest)."""
    root = Path(root)
    return _read_manifest(root)[1] if (root / MANIFEST).is_file() else set()


def _write_manifest(root: Path, head: dict, paths: Iterable[str]) -> None:
    with atomic_write(root / MANIFEST, "w") as f:
        f.write(json.dumps(head, sort_keys=True) + "\n")
        f.writelines(p + "\n" for p in sorted(set(paths)))


def _own_leftover(name: str) -> bool:
    """The lock, or the temp file of a manifest or sidecar write that a killed process never renamed."""
    return name == LOCK or (name.startswith(f".{MANIFEST}.") and name.endswith(".tmp"))


def folder_kind(root: str | os.PathLike) -> str | None:
    """The kind of fite folder ``root`` is by its manifest (None without one)."""
    root = Path(root)
    return _read_manifest(root)[0]["kind"] if (root / MANIFEST).is_file() else None


def check_writable(root: str | os.PathLike, kind: str, *, legacy_marker: str | None = None) -> str:
    """How fite may use ``root``: ``"new"`` (missing or empty), ``"owned"`` (fite's manifest of this
    ``kind``) or ``"legacy"`` (``legacy_marker`` present, made before manifests: resumable, nothing of it
    is ever deleted). Anything else is a ConfigError: fite does not write into folders it did not make."""
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise ConfigError(f"{root}: exists and is not a folder; expected an output folder")
    if not root.exists() or all(_own_leftover(p.name) for p in root.iterdir()):
        return "new"  # a command killed before its first manifest was in place leaves only these
    if (root / MANIFEST).is_file():
        head, _ = _read_manifest(root)
        if head["kind"] != kind:
            raise ConfigError(f"{root}: is a fite {head['kind']} folder, not a {kind} folder; choose another --out")
        return "owned"
    if legacy_marker is not None and (root / legacy_marker).is_file():
        return "legacy"
    raise ConfigError(f"{root}: holds files fite did not write (no {MANIFEST}); choose another --out or empty it")


def _acquire(root: Path) -> Path:
    """Create ``root/.fite-lock`` exclusively; a stale lock (dead pid on this host) is replaced."""
    lock = root / LOCK
    me = {"pid": os.getpid(), "host": socket.gethostname()}
    for _ in range(3):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                owner = json.loads(lock.read_text(encoding="utf-8"))
                pid, host = int(owner["pid"]), str(owner["host"])
            except (OSError, ValueError, KeyError, TypeError):
                pid, host = -1, me["host"]  # unreadable: a writer died between create and write
            if host == me["host"] and (pid < 0 or not pid_alive(pid)):
                with contextlib.suppress(FileNotFoundError):
                    lock.unlink()
                continue
            raise ConfigError(f"{root}: in use by another fite process (pid {pid} on {host}, lock {lock}); "
                              f"wait for it, or delete {lock} if that process is gone") from None
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        return lock
    raise ConfigError(f"{lock}: could not take the lock")


def _settle_pending(root: Path, head: dict, paths: set[str]) -> set[str]:
    """Record what an interrupted command wrote: paths present now that were absent when it began."""
    pending = root / _PENDING
    if not pending.is_file():
        return paths
    try:
        before = set(json.loads(pending.read_text(encoding="utf-8")))
    except (OSError, ValueError, TypeError):
        before = None  # unreadable sidecar: record nothing rather than claim a user's file
    if before is not None:
        paths = paths | (_listing(root) - before)
        _write_manifest(root, head, paths)
    pending.unlink()
    return paths


def _inherited(root: Path) -> bool:
    held = os.environ.get(INHERIT_ENV, "")
    return str(root.resolve()) in {p for p in held.split(os.pathsep) if p}


def inherit_env(env: dict[str, str], *roots: str | os.PathLike) -> dict[str, str]:
    """``env`` for child fite commands that write into ``roots`` while this process holds them: the
    children neither lock nor record those folders (the parent records what they write)."""
    held = [p for p in env.get(INHERIT_ENV, "").split(os.pathsep) if p]
    return {**env, INHERIT_ENV: os.pathsep.join(held + [str(Path(r).resolve()) for r in roots])}


@contextlib.contextmanager
def owned_folder(root: str | os.PathLike, kind: str, *, legacy_marker: str | None = None,
                 fresh: bool = False) -> Iterator[str]:
    """Lock ``root`` and record every path created under it inside the block (see the module docstring).
    A folder a parent fite process passed down (:func:`inherit_env`) is used as it is.

    ``fresh`` first removes what fite recorded (a legacy folder cannot be made fresh: nothing of it is
    known to be fite's). Yields the state :func:`check_writable` found (after ``fresh``: ``"owned"``).
    """
    root = Path(root)
    if _inherited(root):  # a parent fite command holds it and records what is written
        root.mkdir(parents=True, exist_ok=True)
        yield "owned"
        return
    state = check_writable(root, kind, legacy_marker=legacy_marker)
    if fresh and state == "legacy":
        raise ConfigError(f"{root}: was made by an older fite without a manifest ({MANIFEST}), so --fresh cannot "
                          "tell its files from yours; delete the folder yourself or choose another --out")
    root.mkdir(parents=True, exist_ok=True)
    lock = _acquire(root)
    try:
        for p in root.iterdir():  # ours, and no other fite process writes here while we hold the lock
            if p.name != LOCK and _own_leftover(p.name):
                p.unlink(missing_ok=True)
        remove_stale_temps(root, recursive=True)  # writes a killed command never renamed
        head = {"kind": kind, "format": 1}
        paths = _read_manifest(root)[1] if state == "owned" else set()
        if state == "owned":
            paths = _settle_pending(root, head, paths)
        if fresh and state == "owned":
            remove_owned(root, _locked=True)
            paths = set()
        if state != "legacy":
            _write_manifest(root, head, paths)
        before = _listing(root)
        with atomic_write(root / _PENDING, "w") as f:
            json.dump(sorted(before), f)
        try:
            yield "owned" if fresh else state
        finally:
            if state != "legacy":
                _write_manifest(root, head, paths | (_listing(root) - before))
            with contextlib.suppress(FileNotFoundError):
                (root / _PENDING).unlink()
    finally:
        with contextlib.suppress(FileNotFoundError):
            lock.unlink()


def remove_owned(root: str | os.PathLike, *, _locked: bool = False) -> int:
    """Delete the files fite recorded under ``root`` and the recorded folders that are then empty;
    everything else stays. Returns the number of files deleted."""
    root = Path(root)
    if not (root / MANIFEST).is_file():
        return 0
    head, paths = _read_manifest(root)
    lock = None if _locked else _acquire(root)
    try:
        files = sorted(p for p in paths if not p.endswith("/"))
        removed = 0
        for rel in files:
            p = root / rel
            if p.is_file() or p.is_symlink():
                p.unlink()
                removed += 1
        for rel in sorted((p for p in paths if p.endswith("/")), key=lambda s: -s.count("/")):
            with contextlib.suppress(OSError):  # not empty: something of the user's is inside
                (root / rel).rmdir()
        _write_manifest(root, head, ())
        return removed
    finally:
        if lock is not None:
            with contextlib.suppress(FileNotFoundError):
                lock.unlink()
