"""Several local processes of one ``fite`` command through PyTorch's launcher (``--nproc N``)."""

from __future__ import annotations

import os
import subprocess
import sys

__all__ = ["launch", "without_rank_flags", "rank_and_world", "command_argv"]


def rank_and_world() -> tuple[int, int]:
    """(RANK, WORLD_SIZE) as torchrun sets them; (0, 1) for a plain process."""
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def without_rank_flags(argv: list[str]) -> list[str]:
    """A command line minus ``--nproc N`` and ``--threads N`` (the launcher sets threads per rank)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in ("--nproc", "--threads"):
            skip = True
        elif not a.startswith(("--nproc=", "--threads=")):
            out.append(a)
    return out


def command_argv(command: str) -> list[str]:
    """The arguments after ``command`` on this process's command line."""
    return sys.argv[sys.argv.index(command) + 1:] if command in sys.argv else []


def launch(command: str, nproc: int, threads: int | None) -> int:
    """Run ``fite <command>`` with this process's arguments on ``nproc`` local ranks via torchrun
    (``--standalone``: a free port, one machine); each rank gets ``threads`` or cores // nproc threads."""
    per_rank = threads or max(1, (os.cpu_count() or 1) // nproc)
    env = {**os.environ, "OMP_NUM_THREADS": str(per_rank)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}",
           "-m", "fite", command, *without_rank_flags(command_argv(command)), "--threads", str(per_rank)]
    return subprocess.call(cmd, env=env)
