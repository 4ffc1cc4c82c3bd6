"""Datasets: the scan frame format and subject layout, validation, importers."""

from __future__ import annotations

from fite.data.frame import NEEDS, ScanFrame, frame_from_arrays, read_frame, write_frame
from fite.data.subject import SPLITS, Subject

__all__ = [
    "ScanFrame",
    "NEEDS",
    "read_frame",
    "write_frame",
    "frame_from_arrays",
    "Subject",
    "SPLITS",
]
