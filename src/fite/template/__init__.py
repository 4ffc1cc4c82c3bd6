"""Stage 1, the implicit canonical template (method §3): occupancy network, correspondences through the
fixed skinning field (multi-start Broyden), the correspondence pool, training and extraction."""

from __future__ import annotations

from fite.template.build import TemplateResult, build_template, least_posed
from fite.template.config import PRESETS, TemplateConfig, preset
from fite.template.correspondence import (
    Correspondences,
    FieldSampler,
    bone_transforms,
    broyden,
    find_correspondences,
)
from fite.template.network import OccupancyNetwork, pose_condition

__all__ = [
    "TemplateConfig",
    "PRESETS",
    "preset",
    "TemplateResult",
    "build_template",
    "least_posed",
    "OccupancyNetwork",
    "pose_condition",
    "Correspondences",
    "FieldSampler",
    "bone_transforms",
    "broyden",
    "find_correspondences",
]
