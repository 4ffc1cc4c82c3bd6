"""Stage 1, the implicit canonical template (method §3): occupancy network, correspondences through the
fixed skinning field (multi-start Broyden), the correspondence pool, training and extraction."""

from __future__ import annotations

from fite._util.lazy import lazy_exports

_LAZY = {
    "TemplateResult": "fite.template.build",
    "build_template": "fite.template.build",
    "least_posed": "fite.template.build",
    "PRESETS": "fite.template.config",
    "TemplateConfig": "fite.template.config",
    "preset": "fite.template.config",
    "Correspondences": "fite.template.correspondence",
    "FieldSampler": "fite.template.correspondence",
    "bone_transforms": "fite.template.correspondence",
    "broyden": "fite.template.correspondence",
    "find_correspondences": "fite.template.correspondence",
    "OccupancyNetwork": "fite.template.network",
    "pose_condition": "fite.template.network",
}
"""Exported name -> the module that defines it, imported on first use (``fite._util.lazy``)."""

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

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
