"""Units of motion files: plain constants, so a command's parser can show them without loading torch."""

from __future__ import annotations

__all__ = ["CMU_UNIT"]

CMU_UNIT = 0.05644  # metres per CMU BVH unit (1/0.45 inch)
