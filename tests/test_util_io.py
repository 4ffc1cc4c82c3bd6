"""Atomic writes and pickle-free npz I/O."""

from __future__ import annotations

import os
import stat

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
