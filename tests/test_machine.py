"""The machine speed line: factors are the reference seconds over this machine's."""

from __future__ import annotations

from fite import machine


def test_factors_and_line(monkeypatch):
    monkeypatch.setattr(machine, "_matmul_seconds", lambda: machine.REFERENCE["matmul_s"] / 2)
    monkeypatch.setattr(machine, "_numba_seconds", lambda: machine.REFERENCE["numba_s"])
    monkeypatch.setattr(machine, "_poisson_seconds", lambda: machine.REFERENCE["poisson_s"] * 4)
    speed = machine.measure()
    assert speed.factor("matmul") == 2.0 and speed.factor("numba") == 1.0 and speed.factor("poisson") == 0.25
    line = speed.line()
    assert "matmul 2.00x" in line and "numba 1.00x" in line and "Poisson 0.25x" in line
    assert ("AMX yes" in line) == ("amx_tile" in machine.cpu_flags()) and speed.model in line
    assert speed.as_dict()["factors"] == {"matmul": 2.0, "numba": 1.0, "poisson": 0.25}


def test_the_poisson_workload_runs():
    assert 0 < machine._poisson_seconds() < 60
