"""Pose sequences: the MotionSequence format, BVH reading and retargeting, procedural motions."""

from __future__ import annotations

from fite.motion.sequence import MotionSequence

__all__ = ["MotionSequence"]
