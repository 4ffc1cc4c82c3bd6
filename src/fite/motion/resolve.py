"""One resolver for the motions a command takes: a BVH file, a motion ``.npz`` or a procedural name."""

from __future__ import annotations

from pathlib import Path

from fite.errors import ConfigError, DataError
from fite.motion.sequence import MotionSequence

__all__ = ["resolve_motion"]


def resolve_motion(motion, body, *, fps: float = 30.0, seconds: float = 4.0) -> MotionSequence:
    """A MotionSequence for ``body``: as given, a ``.bvh`` (retargeted, resampled to ``fps``), a motion
    ``.npz`` made for this body, or a procedural motion name."""
    from fite.motion.procedural import list_procedural, procedural_motion

    if isinstance(motion, MotionSequence):
        motion.validate()
        motion.check_body(body)
        return motion
    text = str(motion)
    if text.endswith(".bvh"):
        from fite.motion.bvh import read_bvh
        from fite.motion.retarget import retarget_bvh

        if not Path(text).is_file():
            raise DataError(f"{text}: BVH file not found")
        return retarget_bvh(read_bvh(text), body, fps=fps)
    if text.endswith(".npz"):
        return MotionSequence.load(text, body=body)
    if text in list_procedural():
        return procedural_motion(text, body, seconds=seconds, fps=fps)
    raise ConfigError(f"motion {text!r}: expected a .bvh file, a motion .npz or a procedural name "
                      f"({', '.join(list_procedural())})")
