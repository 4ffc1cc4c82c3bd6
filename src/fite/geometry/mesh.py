"""Triangle-mesh helpers shared by every stage: edges, components, submeshes, face and vertex normals."""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

log = logging.getLogger(__name__)

VERTEX_NORMAL_METHODS = ("corners", "faces", "igl", "trimesh")
"""How :func:`vertex_normals` sums; the results agree to rounding but not to the last bit (see there)."""


def edge_counts(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (E, 2) of a triangle mesh and how many faces use each (E,)."""
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)
    e.sort(axis=1)
    n = int(e.max()) + 1 if len(e) else 1
    keys, counts = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)  # 1-D keys: ~4x faster than axis=0
    return np.stack([keys // n, keys % n], axis=1), counts


def mesh_edges(f: np.ndarray) -> np.ndarray:
    """(E, 2) int64 unique undirected edges of a triangle mesh, sorted (smaller index first, then rows)."""
    return edge_counts(np.asarray(f, dtype=np.int64))[0]


def boundary_edge_count(f: np.ndarray) -> int:
    """Edges used by exactly one face: 0 for a closed mesh."""
    return int((edge_counts(np.asarray(f, dtype=np.int64))[1] == 1).sum())


def nonmanifold_edge_count(f: np.ndarray) -> int:
    """Edges shared by more than two faces."""
    return int((edge_counts(np.asarray(f, dtype=np.int64))[1] > 2).sum())


def connected_components(num_nodes: int, edges: np.ndarray) -> tuple[int, np.ndarray]:
    """Count and (N,) labels of the components of the undirected graph with these (E, 2) edges."""
    edges = np.asarray(edges).reshape(-1, 2)
    adj = sp.coo_matrix(
        (np.ones(len(edges), dtype=np.int8), (edges[:, 0], edges[:, 1])), shape=(num_nodes,) * 2
    )
    count, labels = sp.csgraph.connected_components(adj, directed=False)
    return int(count), labels


def component_labels(num_vertices: int, f: np.ndarray) -> np.ndarray:
    """(V,) connected-component label of each vertex (face adjacency via shared vertices)."""
    f = np.asarray(f, dtype=np.int64)
    return connected_components(num_vertices, np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]))[1]


def face_component_count(num_vertices: int, f: np.ndarray) -> int:
    """Number of connected components that contain at least one face."""
    if len(f) == 0:
        return 0
    labels = component_labels(num_vertices, f)
    return int(len(np.unique(labels[np.asarray(f)[:, 0]])))


def submesh(v: np.ndarray, f: np.ndarray, keep_face: np.ndarray, *extra: np.ndarray) -> tuple[np.ndarray, ...]:
    """Faces ``keep_face`` and the vertices they use (plus per-vertex arrays ``extra``), reindexed."""
    f = f[keep_face]
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return (v[used], remap[f], *[e[used] for e in extra])


def largest_component(
    v: np.ndarray, f: np.ndarray, *, adjacency: str = "vertex", size: str = "area"
) -> tuple[np.ndarray, np.ndarray]:
    """Keep the largest connected component of a mesh and drop the vertices it does not use.

    Args:
        v: (V, 3) float vertices.
        f: (F, 3) int faces.
        adjacency: ``"vertex"`` joins faces through shared vertices; ``"edge"`` only through shared
            edges (trimesh's face adjacency), so two parts touching at a vertex stay apart.
        size: ``"area"`` keeps the component of largest surface area, ``"faces"`` the one with the
            most faces (the first on a tie).
    """
    if adjacency == "vertex":
        labels = component_labels(len(v), f)[f[:, 0]]
    elif adjacency == "edge":
        import trimesh

        mesh = trimesh.Trimesh(v, f, process=False)
        labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(f))
    else:
        raise ValueError(f"adjacency {adjacency!r}: expected 'vertex' or 'edge'")
    if size == "area":
        area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
        weight = np.bincount(labels, weights=area)
    elif size == "faces":
        weight = np.bincount(labels)
    else:
        raise ValueError(f"size {size!r}: expected 'area' or 'faces'")
    if len(weight) > 1:
        log.debug("keeping 1 of %d components (%d of %d faces)", len(weight),
                  int((labels == weight.argmax()).sum()), len(f))
    return submesh(v, f, labels == int(np.argmax(weight)))  # type: ignore[return-value]


def face_cross(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F, 3) unnormalised face normals (right-hand rule on the winding), length twice the area."""
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def vertex_normals(v: np.ndarray, f: np.ndarray, *, method: str = "corners", unit: bool = True) -> np.ndarray:
    """(V, 3) vertex normals of a triangle mesh, (0, 0, 0) where undefined.

    The four methods agree to rounding; each caller keeps the one its results were made with:

    - ``"corners"``: area-weighted sum of the incident faces' cross products, accumulated corner by
      corner (``np.add.at``), in ``v``'s dtype;
    - ``"faces"``: the same sum accumulated face by face (``np.bincount``, several times faster);
    - ``"igl"``: libigl's area-weighted ``per_vertex_normals`` (NaN for unused vertices set to 0);
    - ``"trimesh"``: trimesh's ``vertex_normals``.

    Args:
        v: (V, 3) float vertices.
        f: (F, 3) int faces.
        method: one of ``VERTEX_NORMAL_METHODS``.
        unit: False returns the unnormalised sums (``"corners"`` and ``"faces"`` only).
    """
    if method in ("igl", "trimesh"):
        if not unit:
            raise ValueError(f"vertex normals by {method!r} are always unit length")
        if method == "igl":
            import igl

            return np.nan_to_num(igl.per_vertex_normals(v, f))
        import trimesh

        return np.asarray(trimesh.Trimesh(v, f, process=False).vertex_normals, dtype=np.float64)
    if method == "corners":
        cross = face_cross(v, f)
        n = np.zeros_like(v)
        for k in range(3):
            np.add.at(n, f[:, k], cross)
    elif method == "faces":
        fn = face_cross(v, f)
        idx = f.ravel()
        n = np.stack([np.bincount(idx, np.repeat(fn[:, k], 3), minlength=len(v)) for k in range(3)], 1)
    else:
        raise ValueError(f"vertex-normal method {method!r}: expected one of {', '.join(VERTEX_NORMAL_METHODS)}")
    if not unit:
        return n
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
