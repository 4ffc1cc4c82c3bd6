"""Cheap topological facts about triangle meshes: boundary and non-manifold edges, components."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def edge_counts(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (E, 2) of a triangle mesh and how many faces use each (E,)."""
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)
    e.sort(axis=1)
    n = int(e.max()) + 1 if len(e) else 1
    keys, counts = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)  # 1-D keys: ~4x faster than axis=0
    return np.stack([keys // n, keys % n], axis=1), counts


def boundary_edge_count(f: np.ndarray) -> int:
    """Edges used by exactly one face: 0 for a closed mesh."""
    return int((edge_counts(np.asarray(f, dtype=np.int64))[1] == 1).sum())


def nonmanifold_edge_count(f: np.ndarray) -> int:
    """Edges shared by more than two faces."""
    return int((edge_counts(np.asarray(f, dtype=np.int64))[1] > 2).sum())


def component_labels(num_vertices: int, f: np.ndarray) -> np.ndarray:
    """(V,) connected-component label of each vertex (face adjacency via shared vertices)."""
    f = np.asarray(f, dtype=np.int64)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    adj = sp.coo_matrix(
        (np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(num_vertices,) * 2
    )
    return sp.csgraph.connected_components(adj, directed=False)[1]


def face_component_count(num_vertices: int, f: np.ndarray) -> int:
    """Number of connected components that contain at least one face."""
    if len(f) == 0:
        return 0
    labels = component_labels(num_vertices, f)
    return int(len(np.unique(labels[np.asarray(f)[:, 0]])))
