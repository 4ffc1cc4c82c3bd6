"""Real processes killed with SIGKILL resume to the uninterrupted result (benchmarks/kill_resume.py).

The default test kills ``fite train`` (a slow one ``fite template``) once, right after its first
checkpoint lands (so the resume must continue from saved state and take over the stale
``.fite-lock``), and check the final checkpoints bit for bit. The slow test runs every command of the
benchmark with 3 random kill points.
"""

from __future__ import annotations

import importlib.util
import json
import socket
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "kill_resume.py"


def _load_benchmark():
    """The benchmark as a module (benchmarks/ is not a package)."""
    if "kill_resume" in sys.modules:
        return sys.modules["kill_resume"]
    spec = importlib.util.spec_from_file_location("kill_resume", _PATH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["kill_resume"] = mod  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(mod)
    return mod


kr = _load_benchmark()


def _after_first_checkpoint(case):
    return lambda d: any(d.glob(case.checkpoints))


def _assert_bitwise_resume(case, work: Path) -> None:
    """Kill right after the first checkpoint, resume, and require the reference's bits; the reference
    runs alongside the killed run and its resume (in a thread) to halve the wall time."""
    kr.prepare_case(case, work)
    with ThreadPoolExecutor(1) as pool:
        ref = pool.submit(kr.reference_run, case, work)
        t = kr.kill_trial(case, work, lambda: ref.result()[0], 0, 0.0, trigger=_after_first_checkpoint(case))
    ref_dir, got_dir = ref.result()[0], t.folder
    assert t.killed, f"the process exited before the kill ({t.at_kill})"
    assert "stale lock" in t.at_kill, t.at_kill  # the resume had to take over a dead process's lock
    assert t.resumed_ok and t.resume_runs == 1, t
    assert t.resumed_from_state, "the resumed run did not continue from the checkpoint"
    c = t.comparison
    assert c.failures == [] and c.max_diff == 0.0, c.failures
    assert c.compared >= 2, c  # checkpoints and artefacts were actually compared
    ref_ckpts = sorted(p.relative_to(ref_dir) for p in ref_dir.glob(case.checkpoints))
    assert sorted(p.relative_to(got_dir) for p in got_dir.glob(case.checkpoints)) == ref_ckpts
    assert kr.compare_pt(ref_dir / ref_ckpts[-1], got_dir / ref_ckpts[-1], ref_dir, got_dir) == (0.0, [])
    assert kr.leftovers(case.outputs(got_dir)) == []


@pytest.mark.slow  # the train case covers the same machinery in the default suite
def test_template_killed_after_a_checkpoint_resumes_bitwise(tmp_path):
    _assert_bitwise_resume(kr.template_case(steps=12), tmp_path)


def test_train_killed_after_a_checkpoint_resumes_bitwise(tmp_path):
    _assert_bitwise_resume(kr.train_case(epochs=1), tmp_path)


def test_compare_detects_a_changed_tensor(tmp_path):
    """The comparison itself: one flipped bit in a checkpoint tensor is a difference."""
    import torch

    blob = {"model": {"w": torch.arange(6, dtype=torch.float32)}, "step": 3}
    torch.save(blob, tmp_path / "a.pt")
    blob["model"]["w"][2] = torch.nextafter(blob["model"]["w"][2], torch.tensor(10.0))
    torch.save(blob, tmp_path / "b.pt")
    diff, keys = kr.compare_pt(tmp_path / "a.pt", tmp_path / "b.pt", tmp_path, tmp_path)
    assert keys == ["/model/w"] and 0.0 < diff < 1e-5
    assert kr.compare_pt(tmp_path / "a.pt", tmp_path / "a.pt", tmp_path, tmp_path) == (0.0, [])


def test_a_kill_inside_the_first_manifest_write_does_not_shut_the_folder(tmp_path):
    """A command killed while writing its first ``.fite-owned`` leaves its lock and the manifest's
    temp file: the next command must see a new folder (not one "fite did not write"), take the
    lock over and remove the temp file."""
    from fite._util.owned import LOCK, MANIFEST, owned_folder, recorded

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    root = tmp_path / "run"
    root.mkdir()
    (root / LOCK).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname()}))
    (root / f".{MANIFEST}.k2j4x9qa.tmp").write_text('{"format": 1, "ki')
    with owned_folder(root, "thing") as state:
        assert state == "new"
        (root / "a.txt").write_text("x")
    assert sorted(p.name for p in root.iterdir()) == [MANIFEST, "a.txt"]
    assert recorded(root) == {"a.txt"}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(kr.CASES))
def test_every_command_survives_random_kills(tmp_path, name):
    """3 SIGKILLs at random points of the command's reference wall time; every resume is bitwise and
    leaves no lock, sidecar or temp file."""
    report = kr.run_case(kr.CASES[name], tmp_path, kills=3, seed=1)
    for t in report.trials:
        assert t.resumed_ok, t
        assert t.comparison.failures == [] and t.comparison.max_diff == 0.0, t.comparison.failures
        assert t.comparison.compared >= 1


@pytest.mark.slow
def test_a_kill_inside_a_checkpoint_write_leaves_no_temp_file(tmp_path):
    """Killed between ``mkstemp`` and the rename of a checkpoint write: the resume is bitwise and the
    rewrite of that checkpoint removes the dead writer's ``.step-….pt.fite-<host>-<pid>-….tmp``."""
    case = kr.template_case(steps=12)
    kr.prepare_case(case, tmp_path)
    with ThreadPoolExecutor(1) as pool:
        ref = pool.submit(kr.reference_run, case, tmp_path)
        t = kr.kill_trial(case, tmp_path, lambda: ref.result()[0], 0, 0.0,
                          trigger=kr.temp_file_appeared(case, manifest=False), poll_s=0.0005)
    if not (t.killed and "temp file" in t.at_kill):
        pytest.skip(f"the kill missed the write ({t.at_kill})")
    assert t.resumed_ok and t.comparison.max_diff == 0.0
    assert kr.leftovers(case.outputs(t.folder)) == []
