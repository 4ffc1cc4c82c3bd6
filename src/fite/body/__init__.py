"""Bodies: SkinnedBody, kinematics (FK, LBS, inverse LBS) and rotations; sources in ``anny`` and ``smpl``."""

from __future__ import annotations

from fite.body.kinematics import (
    Kinematics,
    apply_transforms,
    blend_transforms,
    forward_kinematics,
    invert_transforms,
    skin_points,
    unskin_points,
)
from fite.body.rotations import (
    axis_angle_to_matrix,
    geodesic_angle,
    matrix_to_axis_angle,
    rotation_between,
)
from fite.body.skinned_body import SMPL_JOINT_NAMES, SMPL_PARENTS, SkinnedBody
from fite.body.smpl import (
    SmplModel,
    body_from_smpl,
    load_smpl_body,
    read_safe_pickle,
    read_smpl_model,
)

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
