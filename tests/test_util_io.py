"""Atomic writes and pickle-free npz I/O."""

from __future__ import annotations

import os
import stat
import subprocess
import sys

import numpy as np
import pytest

from fite._util.io import atomic_write, load_npz, save_npz
from fite.errors import DataError


def test_atomic_write_keeps_old_file_on_error(tmp_path):
    p = tmp_path / "a.txt"
    p.write_text("old")
    with pytest.raises(RuntimeError), atomic_write(p, "w") as f:
        f.write("new")
        raise RuntimeError("boom")
    assert p.read_text() == "old"
    assert [x.name for x in tmp_path.iterdir()] == ["a.txt"]


def _temp_of(tmp_path, name: str, pid: int, host: str | None = None) -> str:
    """The temp-file name ``atomic_write`` gives a write of ``name`` by process ``pid``."""
    from fite._util import io as fio

    return f".{name}.fite-{host or fio._HOST_TAG}-{pid}-k2j4x9qa.tmp"


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_killed_writers_temp_file_is_removed_by_the_next_write(tmp_path):
    """A writer SIGKILLed between creating its temp file and the rename leaves ``.<name>.fite-<host>-
    <pid>-<random>.tmp``; the next write of that file removes it. A live writer's temp (this process),
    another host's, another file's and a file the user named alike stay."""
    dead = _dead_pid()
    names = {"stale": _temp_of(tmp_path, "a.npz", dead), "live": _temp_of(tmp_path, "a.npz", os.getpid()),
             "other_host": _temp_of(tmp_path, "a.npz", dead, host="0badc0de"),
             "other_file": _temp_of(tmp_path, "b.npz", dead), "user": ".a.npz.mine.tmp"}
    for n in names.values():
        (tmp_path / n).write_text("partial")
    save_npz(tmp_path / "a.npz", {"x": np.arange(3)})
    left = {p.name for p in tmp_path.iterdir()}
    assert left == {"a.npz", *names.values()} - {names["stale"]}
    with atomic_write(tmp_path / "a.npz") as f:  # this write's own temp names its writer
        (mine,) = [p.name for p in tmp_path.iterdir() if p.name.startswith(".a.npz.fite-") and
                   f"-{os.getpid()}-" in p.name and p.name != names["live"]]
        f.write(b"x")
    assert not (tmp_path / mine).exists()


def test_owned_folder_removes_dead_writers_temps_below_it(tmp_path):
    from fite._util.owned import owned_folder

    root = tmp_path / "run"
    with owned_folder(root, "thing"):
        (root / "sub").mkdir()
        (root / "sub" / "x.npz").write_text("done")
    dead = _dead_pid()
    stale = root / "sub" / _temp_of(tmp_path, "y.npz", dead)
    live = root / "sub" / _temp_of(tmp_path, "y.npz", os.getpid())
    stale.write_text("partial")
    live.write_text("partial")
    with owned_folder(root, "thing") as state:
        assert state == "owned"
    assert not stale.exists() and live.exists() and (root / "sub" / "x.npz").read_text() == "done"


def test_atomic_write_permissions_follow_umask(tmp_path):
    p = tmp_path / "b.npz"
    save_npz(p, {"x": np.arange(3)})
    mode = stat.S_IMODE(os.stat(p).st_mode)
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask


def test_npz_round_trip_and_object_refusal(tmp_path):
    p = tmp_path / "c.npz"
    save_npz(p, {"x": np.eye(2), "s": np.array("text")})
    z = load_npz(p)
    assert np.array_equal(z["x"], np.eye(2)) and str(z["s"]) == "text"
    with pytest.raises(TypeError, match="object array"):
        save_npz(p, {"bad": np.array([{"a": 1}], dtype=object)})


def test_load_npz_refuses_pickled_objects(tmp_path):
    p = tmp_path / "d.npz"
    np.savez(p, bad=np.array([{"a": 1}], dtype=object))
    with pytest.raises(DataError, match="d.npz"):
        load_npz(p)


def test_a_full_disk_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    import errno

    from fite._util import io as fio

    p = tmp_path / "m.npz"
    save_npz(p, {"x": np.arange(3)})

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(fio.os, "fsync", full)
    with pytest.raises(OSError, match="No space left"):
        save_npz(p, {"x": np.arange(10)})
    assert np.array_equal(load_npz(p)["x"], np.arange(3))
    assert [x.name for x in tmp_path.iterdir()] == ["m.npz"]


def test_a_full_disk_through_the_cli_is_one_line(tmp_path, monkeypatch, capsys, tiny):
    import errno

    from fite import cli
    from fite._util import io as fio

    body = tmp_path / "body.npz"
    tiny.save(body)
    out = tmp_path / "walk.npz"
    out.write_bytes(b"the old file")
    monkeypatch.setattr(fio.os, "fsync", lambda fd: (_ for _ in ()).throw(OSError(errno.ENOSPC, "No space left on device")))
    assert cli.main(["motion", "--procedural", "walk", "--seconds", "0.2", "--body", str(body), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fite: error: ") and "No space left on device" in err[0], err
    assert out.read_bytes() == b"the old file"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["body.npz", "walk.npz"]


def test_writing_onto_a_folder_or_under_a_file_is_a_data_error(tmp_path):
    (tmp_path / "d.npz").mkdir()
    with pytest.raises(DataError, match="is a folder"):
        save_npz(tmp_path / "d.npz", {"x": np.arange(3)})
    (tmp_path / "f").write_text("mine")
    with pytest.raises(DataError, match="is a file, not a folder"):
        save_npz(tmp_path / "f" / "sub" / "x.npz", {"x": np.arange(3)})
    assert (tmp_path / "f").read_text() == "mine"
