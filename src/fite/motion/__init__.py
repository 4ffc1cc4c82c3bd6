"""Pose sequences: the MotionSequence format, BVH reading and retargeting, procedural motions."""

from __future__ import annotations

from fite.motion.bvh import BvhMotion, read_bvh
from fite.motion.procedural import list_procedural, procedural_motion, procedural_period
from fite.motion.resolve import resolve_motion
from fite.motion.retarget import (
    BVH_VARIANTS,
    CMU_UNIT,
    RetargetMap,
    build_retarget_map,
    detect_variant,
    resample_sequence,
    retarget_bvh,
)
from fite.motion.sequence import MotionSequence

__all__ = [
    "MotionSequence", "BvhMotion", "read_bvh", "retarget_bvh", "build_retarget_map", "RetargetMap",
    "detect_variant", "resample_sequence", "BVH_VARIANTS", "CMU_UNIT", "procedural_motion",
    "list_procedural", "procedural_period", "resolve_motion",
]
