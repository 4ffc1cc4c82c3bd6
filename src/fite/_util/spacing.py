"""Evenly spaced selections of a sequence (first and last kept), shared by the scanner's test splits
and the evaluation, so that a split scanned for N evaluated frames holds exactly the frames measured."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

import numpy as np

T = TypeVar("T")


def evenly_spaced(items: Sequence[T], count: int | None) -> list[T]:
    """At most ``count`` of ``items``, evenly spaced with the first and last kept; all if None."""
    if count is None or len(items) <= count:
        return list(items)
    return [items[i] for i in np.linspace(0, len(items) - 1, count).round().astype(int)]
