"""A content-addressed store of paper-protocol measurements (Chamfer, S_cos per mesh pair).

A measurement is a pure function of its inputs: the ground-truth points and normals, the measured
points and normals (or mesh), the Poisson settings, the sample count and the seed. Keyed by a hash of
exactly those, a stored value can only be returned for the same inputs, so evaluating a run again
(e.g. ``fite evaluate runs/demo runs/pop`` after ``fite evaluate runs/demo``) re-meshes only what is
new. One small JSON file per measurement, written atomically; an unreadable entry is measured again.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from fite._util.io import atomic_write

log = logging.getLogger(__name__)

__all__ = ["MEASURE_CACHE_VERSION", "MeasureCache", "measure_key"]

MEASURE_CACHE_VERSION = 1
"""Part of every key: raise it when the protocol's code changes what a measurement returns."""


def measure_key(kind: str, gt: Sequence[np.ndarray], measured: Sequence[np.ndarray],
                settings: Mapping[str, object]) -> str:
    """Hex key of one measurement: ``kind`` ("points": Poisson-meshed first; "mesh": measured as given),
    the arrays' dtypes, shapes and bytes, and the JSON of ``settings`` (Poisson, samples, seed)."""
    h = hashlib.sha256()
    head = {"version": MEASURE_CACHE_VERSION, "kind": kind, "settings": dict(settings)}
    h.update(json.dumps(head, sort_keys=True, default=str).encode())
    for group in (gt, measured):
        h.update(f"[{len(group)}]".encode())
        for a in group:
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
    return h.hexdigest()


class MeasureCache:
    """Measurements stored under ``folder`` (``<key[:2]>/<key>.json``)."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)

    def _path(self, key: str) -> Path:
        return self.folder / key[:2] / f"{key}.json"

    def get(self, key: str) -> tuple[float, float] | None:
        """(chamfer, cos_sim) stored under ``key``; None when absent or unreadable."""
        path = self._path(key)
        try:
            entry = json.loads(path.read_text())
            chamfer, cos = float(entry["chamfer"]), float(entry["cos_sim"])
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError) as e:
            log.warning("measure cache: %s unreadable (%s); measuring again", path, e)
            return None
        if not (math.isfinite(chamfer) and math.isfinite(cos)):
            return None
        return chamfer, cos

    def put(self, key: str, chamfer: float, cos_sim: float) -> None:
        """Store one measurement (finite values only: a NaN is measured again next time)."""
        if not (math.isfinite(chamfer) and math.isfinite(cos_sim)):
            return
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path, "w") as f:
            json.dump({"chamfer": float(chamfer), "cos_sim": float(cos_sim)}, f)
