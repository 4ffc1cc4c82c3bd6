"""The CLI boundary: user errors and file-system refusals are one line with exit 2, bugs one line with exit 1."""

from __future__ import annotations

import errno
import subprocess
import sys
import types

import pytest

from fite import cli
from fite.errors import DataError


@pytest.fixture
def command(monkeypatch):
    """A stand-in for ``fite check`` whose ``run`` raises what the test puts in ``raised``."""
    raised = {}
    module = types.SimpleNamespace(add_arguments=lambda p: p.add_argument("folder"),
                                   run=lambda args: (_ for _ in ()).throw(raised["error"]))
    real = cli.importlib.import_module
    monkeypatch.setattr(cli.importlib, "import_module",
                        lambda name: module if name == "fite.data.commands" else real(name))
    return raised


@pytest.mark.parametrize("error, code, start, part", [
    (DataError("x.npz: field 'pose' has shape (3,)\nexpected (J, 3)"), 2, "fite: error: x.npz", "(3,) expected"),
    (OSError(errno.ENOSPC, "No space left on device", "/out/frame.npz"), 2, "fite: error: /out/frame.npz",
     "No space left"),
    (IsADirectoryError(errno.EISDIR, "Is a directory", "/out/report.png"), 2, "fite: error: /out/report.png",
     "Is a directory"),
    (RuntimeError("shape '[24, 3]' is invalid"), 1, "fite: internal error: RuntimeError", "-v for the traceback"),
    (MemoryError(), 1, "fite: error: out of memory", "smaller preset"),
])
def test_one_line_and_exit_code(command, capsys, error, code, start, part):
    command["error"] = error
    assert cli.main(["check", "somewhere"]) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(start) and part in err[0], err


def test_verbose_prints_the_traceback(command, capsys):
    command["error"] = RuntimeError("boom")
    assert cli.main(["check", "somewhere", "-v"]) == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and err.strip().splitlines()[-1] == (
        "fite: internal error: RuntimeError: boom")


def test_interrupt_is_130(command, capsys):
    command["error"] = KeyboardInterrupt()
    assert cli.main(["check", "somewhere"]) == 130
    assert capsys.readouterr().err.strip() == "fite: interrupted"


def test_the_parser_imports_only_the_chosen_command():
    """``fite --help`` lists every command without importing one (torch alone takes ~3 s), and a
    command's parser imports that command's module only."""
    code = ("import sys; from fite import cli\n"
            "p = cli.build_parser(only='')\n"
            "text = p.format_help()\n"
            "assert all(name in text for name in cli.COMMANDS), text\n"
            "assert 'torch' not in sys.modules and 'pymeshlab' not in sys.modules\n"
            "cli.build_parser(only='motion')\n"
            "assert 'fite.avatar.commands' not in sys.modules and 'fite.synth.generate' not in sys.modules\n")
    subprocess.run([sys.executable, "-c", code], check=True)
