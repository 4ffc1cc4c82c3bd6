"""Nearest neighbours by KD-tree (pykdtree when installed, else scipy's cKDTree); never an N×M matrix."""

from __future__ import annotations

import numpy as np


class KDTree:
    """A KD-tree over (M, 3) reference points, built once and queried many times."""

    def __init__(self, ref: np.ndarray) -> None:
        self.ref = np.ascontiguousarray(ref, dtype=np.float64)
        try:
            from pykdtree.kdtree import KDTree as _Tree
        except ImportError:
            from scipy.spatial import cKDTree as _Tree
        self._tree = _Tree(self.ref)

    def query(self, query: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Distances (N,) or (N, k) float64 and indices int64 of the ``k`` nearest reference points."""
        q = np.ascontiguousarray(query, dtype=np.float64)
        dist, idx = self._tree.query(q, k=k)
        return np.asarray(dist, dtype=np.float64), np.asarray(idx, dtype=np.int64)


def nearest(query: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Euclidean distance (N,) float64 and index (N,) int64 of each query's nearest ``ref`` point."""
    return KDTree(ref).query(query, k=1)
