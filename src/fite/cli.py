"""The ``fite`` command: one subcommand per stage; each handler loads, calls one stage function and saves.

Subcommand modules (``fite.<stage>.commands``) expose ``add_arguments(parser)`` and ``run(args) -> int``.
User errors (FiteError) and refusals of the file system (OSError) print one line, ``fite: error: <message>``,
and exit 2; any other exception prints ``fite: internal error: …`` on one line (``-v`` adds the
traceback) and exits 1.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from fite import __version__
from fite.errors import FiteError

COMMANDS: dict[str, str] = {
    "body": "fite.body.commands",
    "motion": "fite.motion.commands",
    "check": "fite.data.commands",
    "import": "fite.data.importers.commands",
    "synth": "fite.synth.commands",
    "skinning": "fite.skinning.commands",
    "template": "fite.template.commands",
    "train": "fite.avatar.commands.train",
    "animate": "fite.avatar.commands.animate",
    "fit": "fite.avatar.commands.fit",
    "evaluate": "fite.avatar.commands.evaluate",
    "render": "fite.viz.commands",
    "view": "fite.viewer.commands",
    "demo": "fite.demo.commands",
}
"""Command name -> the module with ``add_arguments(parser)`` and ``run(args)``; the first line of the
module's docstring is the command's help."""


def command_help(module: str) -> str:
    """The first docstring line of ``module``, read from its source without importing it (importing every
    command's dependencies would cost seconds on each ``fite --help``)."""
    import ast
    from pathlib import Path

    path = Path(__file__).parent.joinpath(*module.split(".")[1:])
    path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
    doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
    return doc.splitlines()[0] if doc else ""


def _common_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--device", default="auto", help="auto|cpu|cuda[:i] (default auto)")
    common.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    common.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    common.add_argument("--no-progress", action="store_true", help="hide progress bars")
    return common


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``fite`` parser. Every command is listed with its help line; ``only`` names the one whose
    arguments are added (its module imported), ``""`` adds none, None all of them. Importing every
    command's module (torch, pymeshlab, scipy...) costs about 2 s a call, which one command never needs."""
    parser = argparse.ArgumentParser(prog="fite", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"fite {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    common = _common_parser()
    for name, module in COMMANDS.items():
        help_text = command_help(module)
        p = sub.add_parser(name, help=help_text, description=help_text, parents=[common])
        if only is None or only == name:
            importlib.import_module(module).add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(only=argv[0] if argv and argv[0] in COMMANDS else "")
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(message)s",
        stream=sys.stderr,
    )
    from fite import runtime

    runtime.setup()
    try:
        if hasattr(args, "device"):  # one meaning everywhere: resolved (and refused when absent) up front
            args.device = str(runtime.resolve_device(args.device))
        return int(importlib.import_module(args._module).run(args) or 0)
    except FiteError as e:
        print(f"fite: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fite: interrupted", file=sys.stderr)
        return 130
    except OSError as e:  # the file system said no: a full disk, a folder where a file goes, permissions
        _traceback_if(args.verbose)
        where = f"{e.filename}: " if e.filename else ""
        print(f"fite: error: {where}{e.strerror or type(e).__name__}{_RERUN if not args.verbose else ''}",
              file=sys.stderr)
        return 2
    except MemoryError:
        _traceback_if(args.verbose)
        print("fite: error: out of memory; use a smaller preset or --set values that need less", file=sys.stderr)
        return 1
    except Exception as e:  # a bug of fite's: one line, the traceback on request
        _traceback_if(args.verbose)
        print(f"fite: internal error: {type(e).__name__}: {_one_line(e)}{_RERUN if not args.verbose else ''}",
              file=sys.stderr)
        return 1


_RERUN = " (re-run with -v for the traceback)"


def _one_line(e: BaseException) -> str:
    """The message on one line, cut to a length a terminal shows."""
    text = " ".join(str(e).split())
    return text if len(text) <= 600 else text[:597] + "..."


def _traceback_if(verbose: bool) -> None:
    if verbose:
        import traceback

        traceback.print_exc()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
