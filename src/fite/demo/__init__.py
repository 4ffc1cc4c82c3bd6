"""``fite demo``: the embedded default, every stage end to end, with a report."""

from __future__ import annotations

from fite._util.lazy import lazy_exports

_LAZY = {
    "DemoResult": "fite.demo.pipeline",
    "StageRecord": "fite.demo.pipeline",
    "run_demo": "fite.demo.pipeline",
    "stage_commands": "fite.demo.pipeline",
}
"""Exported name -> the module that defines it, imported on first use (``fite._util.lazy``)."""

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

__all__ = ["DemoResult", "StageRecord", "run_demo", "stage_commands"]
