"""The Anny phenotype names and ranges: plain constants, so a command's parser can list them without
loading anny or torch."""

from __future__ import annotations

__all__ = ["PHENOTYPE_NAMES", "PHENOTYPE_RANGES"]

PHENOTYPE_NAMES = (
    "gender", "age", "muscle", "weight", "height", "proportions", "cupsize", "firmness",
    "african", "asian", "caucasian",
)
# Phenotype value ranges (anny's interpolation anchors; age: newborn −1/3 … young 2/3 … old 1).
PHENOTYPE_RANGES = {name: (0.0, 1.0) for name in PHENOTYPE_NAMES} | {"age": (-1 / 3, 1.0)}
