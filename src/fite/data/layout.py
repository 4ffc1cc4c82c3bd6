"""Names of the subject layout: the frame folders and what a subject can be checked for. Plain constants,
so a command's parser can offer them as choices without loading torch."""

from __future__ import annotations

__all__ = ["SPLITS", "USES"]

SPLITS = ("train", "test", "extrapolation")
"""Frame folders: ``extrapolation`` holds optional test frames of another motion than ``train``'s (a
subject with an interpolation split can carry both kinds of test)."""

USES = ("all", "avatar", "evaluate", "pose", "template")
"""What ``fite check --needs`` can check a subject for (``fite.data.check.REQUIRED`` has one entry each)."""
