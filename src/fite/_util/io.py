"""Atomic file writes and pickle-free npz I/O whose reads are bounded by the file's size."""

from __future__ import annotations

import contextlib
import glob
import io
import json
import math
import os
import re
import socket
import struct
import tempfile
import tokenize
import zipfile
import zlib
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

import numpy as np

from fite.errors import DataError, FiteError

_UMASK = os.umask(0)
os.umask(_UMASK)
MAX_DEFLATE_RATIO = 1032  # deflate's limit: one 258-byte match per 2-bit code (zlib's "1032:1")
_DEFLATE_SLACK = 1 << 10  # bytes a member may exceed the ratio by (headers, tiny members)
_NPY_MAGIC = b"\x93NUMPY"
_CHUNK = 1 << 18  # bytes read per call, as numpy's own reader does
# What zipfile, zlib and numpy's .npy header parser raise on corrupt input: the header is a Python
# literal, so the tokenizer raises SyntaxError or TokenError; zipfile raises NotImplementedError and
# RuntimeError for unsupported or encrypted members, struct.error for truncated records.
_READ_ERRORS = (
    zipfile.BadZipFile,
    zlib.error,
    EOFError,
    OSError,
    ValueError,
    TypeError,
    SyntaxError,
    tokenize.TokenError,
    struct.error,
    NotImplementedError,
    RuntimeError,
    OverflowError,
    KeyError,
    IndexError,
)


_HOST_TAG = f"{zlib.crc32(socket.gethostname().encode()):08x}"
"""This host, as it appears in temp-file names (a hash: host names may hold any character)."""
_TEMP_RE = re.compile(r"\.fite-(?P<host>[0-9a-f]{8})-(?P<pid>[0-9]+)-[A-Za-z0-9_]+\.tmp$")


def pid_alive(pid: int) -> bool:
    """Whether a process with ``pid`` runs on this host (one owned by another user counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except (OverflowError, ValueError):
        return False
    return True


def _temp_prefix(name: str) -> str:
    """``.<name>.fite-<host>-<pid>-``: a temp file names its writer, so a dead writer's can be removed."""
    return f".{name}.fite-{_HOST_TAG}-{os.getpid()}-"


def _is_stale_temp(name: str) -> bool:
    m = _TEMP_RE.search(name)
    return bool(m and name.startswith(".") and m["host"] == _HOST_TAG and not pid_alive(int(m["pid"])))


def remove_stale_temps(folder: str | os.PathLike, *, target: str | None = None, recursive: bool = False) -> list[Path]:
    """Delete the temp files that :func:`atomic_write` calls of processes that died before renaming
    them (SIGKILL, power loss); a live writer's, and other hosts', are left alone.

    Args:
        folder: where to look.
        target: only temps of this file name (None: of any name).
        recursive: look in the subfolders too.

    Returns:
        The removed paths.
    """
    folder = Path(folder)
    pattern = f".{glob.escape(target)}.fite-*.tmp" if target is not None else ".*.fite-*.tmp"
    removed = []
    for p in (folder.rglob(pattern) if recursive else folder.glob(pattern)):
        if _is_stale_temp(p.name):
            with contextlib.suppress(FileNotFoundError, IsADirectoryError, PermissionError):
                p.unlink()
                removed.append(p)
    return removed


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[io.IOBase]:
    """Open a temporary file beside ``path``; rename it over ``path`` only if the block succeeds.

    The temp file (``.<name>.fite-<host>-<pid>-<random>.tmp``) is removed when the block raises; one
    left by a writer that was killed is removed by the next write of the same ``path``.
    """
    path = Path(path)
    if path.is_dir():
        raise DataError(f"{path}: is a folder; expected a file path to write")
    blocking = next((p for p in path.parents if p.exists() and not p.is_dir()), None)
    if blocking is not None:
        raise DataError(f"{blocking}: is a file, not a folder; cannot write {path} inside it")
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(path.parent, target=path.name)
    fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(path.name), suffix=".tmp", dir=path.parent)
    os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600 files; give the usual permissions
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_copy(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Copy ``src``'s bytes to ``dst`` through :func:`atomic_write`: a reader never sees half a copy."""
    import shutil

    with open(src, "rb") as f, atomic_write(dst) as out:
        shutil.copyfileobj(f, out, length=1 << 20)


def append_log_line(path: str | os.PathLike, record: dict) -> None:
    """Append ``record`` as one JSON line to a ``log.jsonl``."""
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def truncate_log(path: str | os.PathLike, step: int) -> None:
    """Keep the lines of a ``log.jsonl`` whose ``step`` is at most ``step``: a run resumed from the
    checkpoint of that step rewrites the later ones. A line cut short by a killed writer is dropped."""
    path = Path(path)
    if not path.is_file():
        return
    keep = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if isinstance(record, dict) and isinstance(record.get("step"), int) and record["step"] <= step:
            keep.append(line + "\n")
    with atomic_write(path, "w") as f:
        f.write("".join(keep))


def save_npz(
    path: str | os.PathLike, arrays: Mapping[str, object], *, compress: bool = True
) -> None:
    """Write arrays to ``path`` atomically; object arrays are refused so loading needs no pickle."""
    clean = {}
    for key, value in arrays.items():
        arr = np.asarray(value)
        if arr.dtype == object:
            raise TypeError(f"save_npz: field {key!r} is an object array, which would need pickle")
        clean[key] = arr
    with atomic_write(path) as f:
        (np.savez_compressed if compress else np.savez)(f, **clean)


def load_npz(
    path: str | os.PathLike,
    keys: Iterable[str] | None = None,
    *,
    error: type[FiteError] = DataError,
) -> dict[str, np.ndarray]:
    """Read the arrays of an npz without pickle: all of them, or those of ``keys`` that are present.

    Every member's sizes are checked against the file's size before anything is decompressed or
    allocated, so a small corrupt or hostile file cannot claim gigabytes.

    Args:
        path: the npz file.
        keys: member names to read (absent ones are left out); None reads every member.
        error: the FiteError subclass to raise (BodyModelError for model files).

    Raises:
        error: a missing file, a .npy or other non-zip file, a corrupt archive or member, a member
            needing pickle (object dtype), or sizes that the file cannot hold; naming the file and
            the field.
    """
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: file not found")
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(len(_NPY_MAGIC))
        if head == _NPY_MAGIC:
            raise error(f"{path}: is a single .npy array, not an .npz archive of named fields")
        with zipfile.ZipFile(path) as zf:
            members = _npy_members(zf, path, size, error)
            wanted = members if keys is None else {k: members[k] for k in keys if k in members}
            return {k: _read_member(zf, info, path, k, error) for k, info in wanted.items()}
    except FiteError:
        raise
    except _READ_ERRORS as e:
        raise error(f"{path}: not a readable npz file ({type(e).__name__}: {e})") from e


def _npy_members(
    zf: zipfile.ZipFile, path: Path, size: int, error: type[FiteError]
) -> dict[str, zipfile.ZipInfo]:
    """Member infos by field name (``.npy`` stripped), each checked to fit in the file."""
    members = {}
    for info in zf.infolist():
        name = info.filename
        methods = (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED)
        if info.compress_type not in methods or info.flag_bits & 1:
            raise error(
                f"{path}: member {name!r} is encrypted or uses zip compression method "
                f"{info.compress_type}; expected stored or deflated members, as numpy writes"
            )
        ratio = 1 if info.compress_type == zipfile.ZIP_STORED else MAX_DEFLATE_RATIO
        if (
            info.header_offset + info.compress_size > size
            or info.file_size > ratio * info.compress_size + _DEFLATE_SLACK
        ):
            raise error(
                f"{path}: member {name!r} claims {info.file_size} bytes from "
                f"{info.compress_size} compressed bytes at offset {info.header_offset}; "
                f"the {size}-byte file cannot hold them"
            )
        members[name[:-4] if name.endswith(".npy") else name] = info
    return members


def _read_member(
    zf: zipfile.ZipFile, info: zipfile.ZipInfo, path: Path, key: str, error: type[FiteError]
) -> np.ndarray:
    """One member's array; its header is checked (no pickle, size within the member) first."""
    fmt = np.lib.format
    with zf.open(info) as f:
        version = fmt.read_magic(f)
        # Version 3.0 differs from 2.0 only in the header's text encoding, not in its layout.
        read_header = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
        shape, fortran, dtype = read_header(f)
        data_bytes = info.file_size - f.tell()
        if dtype.hasobject:
            raise error(
                f"{path}: field {key!r} needs pickle to load (dtype {dtype}); fite reads npz files "
                "without pickle, so re-save it with plain numeric or string arrays"
            )
        nbytes = math.prod(shape) * dtype.itemsize
        if min(shape, default=0) < 0 or nbytes > data_bytes:
            raise error(
                f"{path}: field {key!r} claims shape {shape} of {dtype} ({nbytes} bytes); "
                f"the member holds {data_bytes} bytes"
            )
        if version not in ((1, 0), (2, 0)) or dtype.itemsize == 0:
            with zf.open(info) as g:  # utf-8 field names or empty items: numpy's own reader
                return fmt.read_array(g, allow_pickle=False)
        buf = bytearray(nbytes)  # one allocation of the checked size, filled chunk by chunk
        view, pos = memoryview(buf), 0
        while pos < nbytes:
            n = f.readinto(view[pos : pos + _CHUNK])
            if not n:
                raise EOFError(f"field {key!r} ended after {pos} of {nbytes} bytes")
            pos += n
    a = np.frombuffer(buf, dtype=dtype)
    return a.reshape(shape[::-1]).transpose() if fortran else a.reshape(shape)
