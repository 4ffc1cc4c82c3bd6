"""Bodies: SkinnedBody, kinematics (FK, LBS, inverse LBS) and rotations; sources in ``anny`` and ``smpl``."""

from __future__ import annotations

from fite._util.lazy import lazy_exports

_LAZY = {
    "Kinematics": "fite.body.kinematics",
    "apply_transforms": "fite.body.kinematics",
    "blend_transforms": "fite.body.kinematics",
    "forward_kinematics": "fite.body.kinematics",
    "invert_transforms": "fite.body.kinematics",
    "skin_points": "fite.body.kinematics",
    "unskin_points": "fite.body.kinematics",
    "axis_angle_to_matrix": "fite.body.rotations",
    "geodesic_angle": "fite.body.rotations",
    "matrix_to_axis_angle": "fite.body.rotations",
    "rotation_between": "fite.body.rotations",
    "SMPL_JOINT_NAMES": "fite.body.skinned_body",
    "SMPL_PARENTS": "fite.body.skinned_body",
    "SkinnedBody": "fite.body.skinned_body",
    "SmplModel": "fite.body.smpl",
    "body_from_smpl": "fite.body.smpl",
    "load_smpl_body": "fite.body.smpl",
    "read_safe_pickle": "fite.body.smpl",
    "read_smpl_model": "fite.body.smpl",
}
"""Exported name -> the module that defines it, imported on first use (``fite._util.lazy``)."""

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

__all__ = [
    "SkinnedBody",
    "SMPL_JOINT_NAMES",
    "SMPL_PARENTS",
    "Kinematics",
    "forward_kinematics",
    "blend_transforms",
    "apply_transforms",
    "skin_points",
    "unskin_points",
    "invert_transforms",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "geodesic_angle",
    "rotation_between",
    "SmplModel",
    "read_smpl_model",
    "body_from_smpl",
    "load_smpl_body",
    "read_safe_pickle",
]
