"""Importers: bring CAPE, POP/ReSynth and plain scan folders into fite's subject layout (``fite.data.subject``)."""

from __future__ import annotations

from fite._util.lazy import lazy_exports

_LAZY = {
    "ImportResult": "fite.data.importers._layout",
    "ImportSettings": "fite.data.importers._layout",
    "SourceFrame": "fite.data.importers._layout",
    "SplitSpec": "fite.data.importers._layout",
    "assign_splits": "fite.data.importers._layout",
    "parse_frames": "fite.data.importers._layout",
    "parse_split": "fite.data.importers._layout",
    "write_subject": "fite.data.importers._layout",
    "import_cape": "fite.data.importers.cape",
    "list_cape_frames": "fite.data.importers.cape",
    "FitSettings": "fite.data.importers.fit",
    "PoseFit": "fite.data.importers.fit",
    "fit_poses": "fite.data.importers.fit",
    "import_resynth": "fite.data.importers.resynth",
    "list_resynth_frames": "fite.data.importers.resynth",
    "import_scans": "fite.data.importers.scans",
    "list_scan_frames": "fite.data.importers.scans",
}
"""Exported name -> the module that defines it, imported on first use (``fite._util.lazy``)."""

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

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
