"""Datasets: the scan frame format and subject layout, validation, occupancy, surface sampling, importers."""

from __future__ import annotations

from fite.data.frame import NEEDS, ScanFrame, frame_from_arrays, read_frame, write_frame
from fite.data.occupancy import (
    OccupancyQuery,
    inside_mask,
    winding_number,
    winding_number_reference,
)
from fite.data.sampling import SurfaceSamples, face_areas_normals, sample_surface
from fite.data.subject import SPLITS, Subject

__all__ = [
    "ScanFrame",
    "NEEDS",
    "read_frame",
    "write_frame",
    "frame_from_arrays",
    "Subject",
    "SPLITS",
    "SurfaceSamples",
    "sample_surface",
    "face_areas_normals",
    "OccupancyQuery",
    "winding_number",
    "inside_mask",
    "winding_number_reference",
]
