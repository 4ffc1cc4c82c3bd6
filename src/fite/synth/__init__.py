"""Synthetic clothed scans: garments and outfits fitted on the Anny body, and their
pose-dependent deformation (hanging skirts, folds, collision with the body), the simulated scanner
and the `fite synth` driver."""

from __future__ import annotations

from fite.synth.deform import (
    Deformer,
    DeformOptions,
    FrameContext,
    pose_body_visible,
    pose_outfit,
)
from fite.synth.garments import (
    EMBEDDED_OUTFITS,
    Garment,
    MhcloBinding,
    Outfit,
    detect_skirt,
    embedded_outfit,
    make_outfit,
    mhclo_garment,
    outfit_from_files,
    read_mhclo,
)
from fite.synth.generate import (
    SynthReport,
    frame_quality,
    generate_subject,
    pick_frames,
    resolve_motion,
)
from fite.synth.scanner import (
    ScannerSettings,
    ScanResult,
    scan_frame,
    scan_visible_surface,
    scanner_views,
)

__all__ = [
    "DeformOptions",
    "Deformer",
    "FrameContext",
    "pose_body_visible",
    "pose_outfit",
    "EMBEDDED_OUTFITS",
    "Garment",
    "MhcloBinding",
    "Outfit",
    "detect_skirt",
    "embedded_outfit",
    "make_outfit",
    "mhclo_garment",
    "outfit_from_files",
    "read_mhclo",
    "ScannerSettings",
    "ScanResult",
    "scan_frame",
    "scan_visible_surface",
    "scanner_views",
    "SynthReport",
    "frame_quality",
    "generate_subject",
    "pick_frames",
    "resolve_motion",
]
