"""Synthetic clothed scans (issue 4): garments and outfits fitted on the Anny body, and their
pose-dependent deformation (hanging skirts, folds, collision with the body)."""

from __future__ import annotations

from fite.data.synth.deform import (
    Deformer,
    DeformOptions,
    FrameContext,
    pose_body_visible,
    pose_outfit,
)
from fite.data.synth.garments import (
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
]
