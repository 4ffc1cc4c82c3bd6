"""Synthetic clothed scans: garments and outfits fitted on the Anny body, and their
pose-dependent deformation (hanging skirts, folds, collision with the body), the simulated scanner
and the `fite synth` driver."""

from __future__ import annotations

from fite._util.lazy import lazy_exports

_LAZY = {
    "Deformer": "fite.synth.deform",
    "DeformOptions": "fite.synth.deform",
    "FrameContext": "fite.synth.deform",
    "pose_body_visible": "fite.synth.deform",
    "pose_outfit": "fite.synth.deform",
    "EMBEDDED_OUTFITS": "fite.synth.garments",
    "Garment": "fite.synth.garments",
    "MhcloBinding": "fite.synth.garments",
    "Outfit": "fite.synth.garments",
    "detect_skirt": "fite.synth.garments",
    "embedded_outfit": "fite.synth.garments",
    "make_outfit": "fite.synth.garments",
    "mhclo_garment": "fite.synth.garments",
    "outfit_from_files": "fite.synth.garments",
    "read_mhclo": "fite.synth.garments",
    "SynthReport": "fite.synth.generate",
    "frame_quality": "fite.synth.generate",
    "generate_subject": "fite.synth.generate",
    "pick_frames": "fite.synth.generate",
    "resolve_motion": "fite.synth.generate",
    "ScannerSettings": "fite.synth.scanner",
    "ScanResult": "fite.synth.scanner",
    "scan_frame": "fite.synth.scanner",
    "scan_visible_surface": "fite.synth.scanner",
    "scanner_views": "fite.synth.scanner",
}
"""Exported name -> the module that defines it, imported on first use (``fite._util.lazy``)."""

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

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
