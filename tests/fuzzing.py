"""Hypothesis strategies shared by the loaders' fuzz tests."""

from __future__ import annotations

import struct
from collections.abc import Callable

from hypothesis import strategies as st


@st.composite
def mutated(draw, seeds: Callable[[], list[bytes]]) -> bytes:
    """A seed with 1-4 edits: a byte changed, a slice cut, deleted or inserted, a size rewritten."""
    b = bytearray(draw(st.sampled_from(seeds())))
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, max(len(b) - 1, 0)))
        kind = draw(st.sampled_from(("flip", "cut", "delete", "insert", "uint32")))
        if kind == "flip" and b:
            b[i] = draw(st.integers(0, 255))
        elif kind == "cut":
            del b[i:]
        elif kind == "delete":
            del b[i : i + draw(st.integers(1, 64))]
        elif kind == "insert":
            b[i:i] = draw(st.binary(min_size=1, max_size=16))
        else:
            b[i : i + 4] = struct.pack(
                "<I", draw(st.sampled_from([0, 1, 255, 2**31 - 1, 2**32 - 2]))
            )
    return bytes(b)
