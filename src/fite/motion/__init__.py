"""Pose sequences: the MotionSequence format, BVH reading and retargeting, procedural motions."""

from __future__ import annotations

from fite._util.lazy import lazy_exports

_LAZY = {
    "BvhMotion": "fite.motion.bvh",
    "read_bvh": "fite.motion.bvh",
    "list_procedural": "fite.motion.procedural",
    "procedural_motion": "fite.motion.procedural",
    "procedural_period": "fite.motion.procedural",
    "resolve_motion": "fite.motion.resolve",
    "concatenate_motions": "fite.motion.resolve",
    "motion_parts": "fite.motion.spec",
    "BVH_VARIANTS": "fite.motion.retarget",
    "CMU_UNIT": "fite.motion.units",
    "RetargetMap": "fite.motion.retarget",
    "build_retarget_map": "fite.motion.retarget",
    "detect_variant": "fite.motion.retarget",
    "resample_sequence": "fite.motion.retarget",
    "retarget_bvh": "fite.motion.retarget",
    "MotionSequence": "fite.motion.sequence",
}
"""Exported name -> the module that defines it, imported on first use (``fite._util.lazy``)."""

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

__all__ = [
    "MotionSequence", "BvhMotion", "read_bvh", "retarget_bvh", "build_retarget_map", "RetargetMap",
    "detect_variant", "resample_sequence", "BVH_VARIANTS", "CMU_UNIT", "procedural_motion",
    "list_procedural", "procedural_period", "resolve_motion", "concatenate_motions", "motion_parts",
]
