"""Importers: bring CAPE, POP/ReSynth and plain scan folders into fite's subject layout (``fite.data.subject``)."""

from __future__ import annotations

from fite.data.importers._layout import (
    ImportResult,
    ImportSettings,
    SourceFrame,
    SplitSpec,
    assign_splits,
    parse_frames,
    parse_split,
    write_subject,
)
from fite.data.importers.cape import import_cape, list_cape_frames
from fite.data.importers.fit import FitSettings, PoseFit, fit_poses
from fite.data.importers.resynth import import_resynth, list_resynth_frames
from fite.data.importers.scans import import_scans, list_scan_frames

__all__ = [
    "ImportResult",
    "ImportSettings",
    "SourceFrame",
    "SplitSpec",
    "assign_splits",
    "parse_frames",
    "parse_split",
    "write_subject",
    "import_scans",
    "list_scan_frames",
    "import_cape",
    "list_cape_frames",
    "import_resynth",
    "list_resynth_frames",
    "FitSettings",
    "PoseFit",
    "fit_poses",
]
