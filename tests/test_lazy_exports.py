"""Package re-exports load on first use: every exported name resolves, and ``--help`` imports no torch."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

PACKAGES = ["fite._util", "fite.avatar", "fite.body", "fite.data", "fite.data.importers", "fite.demo",
            "fite.eval", "fite.motion", "fite.posmap", "fite.skinning", "fite.synth", "fite.template",
            "fite.viz"]


@pytest.mark.parametrize("name", PACKAGES)
def test_every_exported_name_resolves_to_its_module_object(name: str) -> None:
    pkg = importlib.import_module(name)
    for export in pkg.__all__:
        value = getattr(pkg, export)
        module = importlib.import_module(pkg._LAZY[export])
        assert value is getattr(module, export)
    assert set(pkg.__all__) <= set(dir(pkg))
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        pkg.not_a_name  # noqa: B018


def test_command_parsers_import_no_torch() -> None:
    """Building every command's parser (what ``fite <cmd> --help`` does) loads neither torch nor numba."""
    code = ("import sys; from fite.cli import COMMANDS, build_parser\n"
            "for name in COMMANDS: build_parser(only=name)\n"
            "print(sorted(m for m in ('torch', 'numba', 'pymeshlab', 'scipy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
