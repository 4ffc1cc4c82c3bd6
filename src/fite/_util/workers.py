"""Worker processes that end with the process that started them."""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

__all__ = ["die_with_parent"]

_PR_SET_PDEATHSIG = 1


def _watch_parent(parent: int, period_s: float) -> None:
    while os.getppid() == parent:
        time.sleep(period_s)
    os._exit(1)  # noqa: SLF001 - the parent is gone: stop now, write nothing more


def die_with_parent(parent: int | None = None, period_s: float = 1.0) -> None:
    """Pool initializer: the worker is killed when its parent (pid ``parent``; None: the current
    parent) dies, even by SIGKILL.

    On Linux the kernel sends SIGKILL (``prctl(PR_SET_PDEATHSIG)``); elsewhere, and as a backstop, a
    daemon thread exits the worker once its parent pid changes."""
    parent = os.getppid() if parent is None else parent
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)  # noqa: SLF001
    threading.Thread(target=_watch_parent, args=(parent, period_s), daemon=True).start()
