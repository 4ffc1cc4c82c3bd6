"""Datasets: the scan frame format and subject layout, validation, importers."""

from __future__ import annotations

from fite._util.lazy import lazy_exports

_LAZY = {
    "NEEDS": "fite.data.frame",
    "ScanFrame": "fite.data.frame",
    "frame_from_arrays": "fite.data.frame",
    "read_frame": "fite.data.frame",
    "write_frame": "fite.data.frame",
    "SPLITS": "fite.data.subject",
    "Subject": "fite.data.subject",
}
"""Exported name -> the module that defines it, imported on first use (``fite._util.lazy``)."""

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

__all__ = [
    "ScanFrame",
    "NEEDS",
    "read_frame",
    "write_frame",
    "frame_from_arrays",
    "Subject",
    "SPLITS",
]
