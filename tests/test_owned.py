"""Owned folders: fite deletes only what it recorded, refuses folders it did not make, and locks them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from fite._util.owned import LOCK, MANIFEST, inherit_env, owned_folder, recorded, remove_owned
from fite.errors import ConfigError


def _write(path, text="x"):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_records_what_was_written_and_removes_only_that(tmp_path):
    root = tmp_path / "out"
    with owned_folder(root, "thing") as state:
        assert state == "new"
        _write(root / "train" / "00000.npz")
        _write(root / "subject.json")
    assert recorded(root) == {"train/", "train/00000.npz", "subject.json"}
    _write(root / "train" / "mine.npz", "user")  # the user's, added later
    _write(root / "notes" / "readme.txt", "user")
    with owned_folder(root, "thing", fresh=True) as state:
        assert state == "owned"
        assert not (root / "train" / "00000.npz").exists() and not (root / "subject.json").exists()
        _write(root / "train" / "00001.npz")
    assert (root / "train" / "mine.npz").read_text() == "user"
    assert (root / "notes" / "readme.txt").read_text() == "user"
    assert recorded(root) == {"train/00001.npz"}  # train/ already existed (it holds the user's file)
    assert remove_owned(root) == 1
    assert sorted(p.relative_to(root).as_posix() for p in root.rglob("*")) == [
        MANIFEST, "notes", "notes/readme.txt", "train", "train/mine.npz"]


def test_empty_recorded_folders_go(tmp_path):
    root = tmp_path / "out"
    with owned_folder(root, "thing"):
        _write(root / "a" / "b" / "c.npz")
    assert remove_owned(root) == 1
    assert [p.name for p in root.iterdir()] == [MANIFEST]


def test_refuses_foreign_and_other_kinds(tmp_path):
    _write(tmp_path / "mine" / "train" / "mine.npz", "user")
    with pytest.raises(ConfigError, match="fite did not write"):
        with owned_folder(tmp_path / "mine", "thing", fresh=True):
            pass
    assert (tmp_path / "mine" / "train" / "mine.npz").read_text() == "user"
    assert not (tmp_path / "mine" / LOCK).exists()
    with owned_folder(tmp_path / "a", "thing"):
        _write(tmp_path / "a" / "f")
    with pytest.raises(ConfigError, match="a fite thing folder, not a demo run folder"):
        with owned_folder(tmp_path / "a", "demo run"):
            pass
    _write(tmp_path / "file")
    with pytest.raises(ConfigError, match="not a folder"):
        with owned_folder(tmp_path / "file", "thing"):
            pass


def test_legacy_folders_resume_but_are_never_emptied(tmp_path):
    root = tmp_path / "old"
    _write(root / "subject.json", "{}")
    _write(root / "train" / "00000.npz")
    with owned_folder(root, "thing", legacy_marker="subject.json") as state:
        assert state == "legacy"
    assert not (root / MANIFEST).exists()
    with pytest.raises(ConfigError, match="older fite"):
        with owned_folder(root, "thing", legacy_marker="subject.json", fresh=True):
            pass
    assert (root / "train" / "00000.npz").is_file()


def test_second_process_is_refused_and_stale_locks_are_taken(tmp_path):
    root = tmp_path / "run"
    with owned_folder(root, "thing"):
        with pytest.raises(ConfigError, match=rf"in use by another fite process \(pid {os.getpid()}"):
            with owned_folder(root, "thing"):
                pass
    assert not (root / LOCK).exists()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (root / LOCK).write_text(json.dumps({"pid": dead.pid, "host": os.uname().nodename}))
    with owned_folder(root, "thing"):  # the owner is gone: the lock is stale
        assert json.loads((root / LOCK).read_text())["pid"] == os.getpid()
    (root / LOCK).write_text("")  # a writer that died between creating and filling the lock
    with owned_folder(root, "thing"):
        pass


def test_lock_of_a_live_process_and_inherited_folders(tmp_path):
    root = tmp_path / "run"
    code = textwrap.dedent(f"""
        import sys, time
        from fite._util.owned import owned_folder
        with owned_folder({str(root)!r}, "thing"):
            print("held", flush=True)
            time.sleep(60)
    """)
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(ConfigError, match=f"pid {holder.pid}"):
            with owned_folder(root, "thing"):
                pass
        child = textwrap.dedent(f"""
            from pathlib import Path
            from fite._util.owned import owned_folder
            with owned_folder({str(root)!r}, "other kind"):
                Path({str(root / 'child.txt')!r}).write_text("x")
        """)
        env = inherit_env(dict(os.environ), root)
        subprocess.run([sys.executable, "-c", child], env=env, check=True)
        assert (root / "child.txt").is_file()
    finally:
        holder.kill()
        holder.wait()


def test_files_of_a_killed_command_are_recorded_by_the_next(tmp_path):
    root = tmp_path / "run"
    code = textwrap.dedent(f"""
        import os, signal
        from pathlib import Path
        from fite._util.owned import owned_folder
        with owned_folder({str(root)!r}, "thing"):
            Path({str(root / 'frame.npz')!r}).write_text("x")
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", code])
    assert proc.returncode == -signal.SIGKILL
    assert "frame.npz" not in recorded(root)
    _write(root / LOCK, json.dumps({"pid": 2**22 + 7, "host": os.uname().nodename}))  # left by the killed one
    with owned_folder(root, "thing", fresh=True):
        assert not (root / "frame.npz").exists()  # recorded on entry, then removed by fresh


def test_worker_processes_die_with_their_parent(tmp_path):
    pids = tmp_path / "pids"
    code = textwrap.dedent(f"""
        import multiprocessing, os, time
        from concurrent.futures import ProcessPoolExecutor
        from fite._util.workers import die_with_parent

        def job(_):
            with open({str(pids)!r}, "a") as f:
                f.write(f"{{os.getpid()}}\\n")
            time.sleep(120)

        if __name__ == "__main__":
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(2, mp_context=ctx, initializer=die_with_parent,
                                     initargs=(os.getpid(),)) as pool:
                list(pool.map(job, range(2)))
    """)
    script = tmp_path / "parent.py"
    script.write_text(code)
    parent = subprocess.Popen([sys.executable, str(script)])
    deadline = time.time() + 60
    while time.time() < deadline and len(pids.read_text().split() if pids.exists() else []) < 2:
        time.sleep(0.1)
    workers = [int(p) for p in pids.read_text().split()]
    assert len(workers) == 2
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.time() + 10
    alive = workers
    while alive and time.time() < deadline:
        time.sleep(0.1)
        alive = [p for p in workers if _alive(p)]
    assert not alive, f"workers {alive} outlived their parent"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie (reaped by init later) is dead
        return f.read().split(")")[-1].split()[0] != "Z"


def test_a_command_writing_into_a_demo_run_keeps_the_demo_folder(tmp_path):
    """``fite evaluate runs/demo`` (or fit/animate) locks the demo's folder as the run it is: the
    manifest stays a demo run's and records what the command wrote."""
    from fite._util.owned import folder_kind
    from fite.avatar.run import RunFolder

    root = tmp_path / "demo"
    with owned_folder(root, "demo run"):
        (root / "config.yaml").write_text("trained")
    with RunFolder(root).holding(root / "report"):
        assert (root / LOCK).is_file()
        (root / "report").mkdir()
        (root / "report" / "metrics_test.md").write_text("table")
    assert folder_kind(root) == "demo run" and "report/metrics_test.md" in recorded(root)
    assert not (root / LOCK).exists()
