"""The bad-input table (benchmarks/bad_inputs.py): every case a one-line error or a clean run, no file lost."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bad_inputs.py"


def _module():
    spec = importlib.util.spec_from_file_location("bad_inputs", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def test_at_least_a_hundred_cases_in_every_group():
    cases = _module()._cases()
    assert len(cases) >= 100
    assert len({c.group for c in cases}) >= 10


@pytest.mark.slow
def test_every_bad_input_is_a_one_line_error_and_loses_nothing(tmp_path):
    mod = _module()
    results = mod.run_all(tmp_path, echo=lambda s: None)
    bad = [(r.case.group, r.case.name, r.code, r.last_line) for r in results if not r.passed]
    assert not bad, bad
    assert sum(r.traceback for r in results) == 0
    assert sum(len(r.lost) for r in results) == 0


@pytest.mark.slow
def test_folder_and_config_cases(tmp_path):
    """The data-loss and configuration groups alone (a minute; each is also tested per command)."""
    mod = _module()
    results = mod.run_all(tmp_path, {"folders", "YAML"}, echo=lambda s: None)
    assert len(results) >= 15
    bad = [(r.case.name, r.code, r.last_line) for r in results if not r.passed]
    assert not bad, bad
