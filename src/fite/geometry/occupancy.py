"""Inside/outside of closed meshes by the generalized winding number (method §1.4, §3.3, §6.6).

FITE labels stage-1 sample points with kaolin's ray-parity ``check_sign``; LBS-posed bodies and
scans self-intersect, where parity flips wrongly, so fite uses the generalized winding number
instead (Jacobson et al. 2013): the sum over faces of the signed solid angle each face subtends at
the query, divided by 4π. It is 1 inside a closed outward-oriented mesh, 0 outside, 2 where two
closed parts overlap, and varies smoothly (fractional values) across the holes of an open mesh.

The fast path is libigl's Barnes-Hut ``FastWindingNumberBVH`` (Barill et al. 2018), built once
per mesh (:class:`OccupancyQuery`). libigl releases the GIL while it evaluates, so large query
batches are split over a few threads. :func:`winding_number_reference` is an exact, brute-force,
vectorised numpy evaluation (Van Oosterom–Strackee solid angles) that the tests compare with.

Behaviour on open meshes: the winding number is fractional near a hole (about 0.5 in the hole's
plane) and tends to the closed-mesh value away from it, so ``inside`` with threshold 0.5 behaves
like a "soft closing" of small holes; large holes give unreliable labels. Importers should close
scans (e.g. :func:`fite.geometry.poisson_mesh`) before stage 1.
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from fite._util.checks import check_finite, check_shape
from fite._util.deps import require
from fite.errors import MeshError

log = logging.getLogger(__name__)

DEFAULT_ACCURACY = 2.0
"""Barnes-Hut accuracy scale of libigl (its recommended value). On the Anny body subdivided
once (107k faces) the largest error against the exact winding number is 0.006 at 2.0 and 0.12 at
1.0 (no label change for points > 1 mm from the surface at either), and 1.0 is ~3.5x faster."""

MIN_QUERIES_PER_THREAD = 8192
"""Below this many queries per thread, splitting across threads costs more than it gains."""

DEFAULT_CHUNK = 1 << 20
"""Queries per libigl call in :func:`winding_number`: bounds the float64 copies to ~50 MB."""

DEFAULT_REFERENCE_PAIRS = 1 << 21
"""(query, face) pairs per chunk of the brute-force reference: ~16 arrays of 16 MB each."""


def _check_mesh(v, f, *, what: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Normalise to contiguous (V, 3) float64 and (F, 3) int64 and check values."""
    check_shape(f"{what} vertices", v, "V 3")
    check_shape(f"{what} faces", f, "F 3")
    v = np.ascontiguousarray(v, dtype=np.float64)
    f_in = np.asarray(f)
    if not np.issubdtype(f_in.dtype, np.integer):
        raise MeshError(f"{what}: field 'faces' has dtype {f_in.dtype}; expected integer indices")
    f = np.ascontiguousarray(f_in, dtype=np.int64)
    check_finite(f"{what} vertices", v)
    if len(f) == 0:
        raise MeshError(f"{what}: field 'faces' is empty; expected a closed triangle mesh")
    lo, hi = int(f.min()), int(f.max())
    if lo < 0 or hi >= len(v):
        raise MeshError(
            f"{what}: field 'faces' indexes vertices {lo}..{hi}; expected 0..{len(v) - 1}"
        )
    return v, f


def _check_queries(queries) -> np.ndarray:
    check_shape("queries", queries, "N 3")
    q = np.ascontiguousarray(queries, dtype=np.float64)
    check_finite("queries", q)
    return q


def _default_threads() -> int:
    # torch's count is the process-wide knob (runtime.setup; 1 inside DataLoader workers).
    return max(1, torch.get_num_threads())


class OccupancyQuery:
    """Winding numbers of many query batches against one mesh, with the hierarchy built once.

    Building costs about 0.07 s for 100k faces; a query then costs about 2 µs per thread within a
    few cm of the surface and 0.5 µs far from it (accuracy 2). Batches of at least
    ``2 * MIN_QUERIES_PER_THREAD`` points are split over threads. Picklable (the hierarchy is
    rebuilt on load), so it can be handed to DataLoader workers.

    Args:
        v: (V, 3) float vertices, metres.
        f: (F, 3) int faces, outward-oriented (counter-clockwise seen from outside).
        accuracy: Barnes-Hut accuracy scale (larger is slower and more exact; see
            ``DEFAULT_ACCURACY``).
        num_threads: threads per query batch; None uses ``torch.get_num_threads()``.
        chunk_size: queries per libigl call.

    Raises:
        ShapeError, NonFiniteError, MeshError: on a malformed mesh.
    """

    def __init__(
        self,
        v: np.ndarray,
        f: np.ndarray,
        *,
        accuracy: float = DEFAULT_ACCURACY,
        num_threads: int | None = None,
        chunk_size: int = DEFAULT_CHUNK,
    ) -> None:
        self.v, self.f = _check_mesh(v, f)
        if not accuracy > 0:
            raise ValueError(f"accuracy must be > 0, got {accuracy}")
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.accuracy = float(accuracy)
        self.num_threads = num_threads
        self.chunk_size = int(chunk_size)
        self._build()

    def _build(self) -> None:
        igl = require("igl", feature="winding-number occupancy")
        self._bvh = igl.FastWindingNumberBVH()
        self._bvh.init(self.v, self.f, 2)  # Taylor order 2: libigl's default; 3 measured no better

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        del state["_bvh"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._build()

    def winding_number(self, queries: np.ndarray) -> np.ndarray:
        """Generalized winding numbers at the queries.

        Args:
            queries: (N, 3) float points, same frame as the mesh.

        Returns:
            (N,) float64 winding numbers: ~1 inside, ~0 outside, ~k inside k overlapping parts.
        """
        q = _check_queries(queries)
        n = len(q)
        if n == 0:
            return np.zeros(0, dtype=np.float64)
        threads = self.num_threads if self.num_threads is not None else _default_threads()
        threads = max(1, min(int(threads), n // MIN_QUERIES_PER_THREAD))
        # 4 chunks per thread balance the load (near-surface queries cost ~4x far ones).
        num_chunks = max(4 * threads if threads > 1 else 1, -(-n // self.chunk_size))
        if num_chunks == 1:
            return self._bvh.winding_number(q, self.accuracy)
        bounds = np.linspace(0, n, num_chunks + 1).astype(np.int64)
        out = np.zeros(n, dtype=np.float64)

        def run(i: int) -> None:
            a, b = bounds[i], bounds[i + 1]
            out[a:b] = self._bvh.winding_number(q[a:b], self.accuracy)

        if threads == 1:
            for i in range(num_chunks):  # a loop over chunks of queries, not over points
                run(i)
        else:
            with ThreadPoolExecutor(threads) as pool:
                list(pool.map(run, range(num_chunks)))
        return out

    def inside(self, queries: np.ndarray, *, threshold: float = 0.5) -> np.ndarray:
        """(N,) bool: winding number above ``threshold`` (inside at least one closed part)."""
        return self.winding_number(queries) > threshold


def winding_number(
    v: np.ndarray,
    f: np.ndarray,
    queries: np.ndarray,
    *,
    accuracy: float = DEFAULT_ACCURACY,
    num_threads: int | None = None,
    chunk_size: int = DEFAULT_CHUNK,
) -> np.ndarray:
    """Fast generalized winding numbers of a triangle mesh at the queries (libigl).

    Builds the hierarchy for this one call; use :class:`OccupancyQuery` for repeated batches.

    Args:
        v: (V, 3) float vertices.
        f: (F, 3) int outward-oriented faces.
        queries: (N, 3) float points.
        accuracy: Barnes-Hut accuracy scale.
        num_threads: threads; None uses ``torch.get_num_threads()``.
        chunk_size: queries per libigl call.

    Returns:
        (N,) float64 winding numbers (1 inside, 0 outside a closed mesh; fractional near holes).
    """
    occ = OccupancyQuery(v, f, accuracy=accuracy, num_threads=num_threads, chunk_size=chunk_size)
    return occ.winding_number(queries)


def inside_mask(
    v: np.ndarray, f: np.ndarray, queries: np.ndarray, *, threshold: float = 0.5
) -> np.ndarray:
    """(N,) bool occupancy of the queries: winding number above ``threshold``.

    Args:
        v: (V, 3) float vertices.
        f: (F, 3) int outward-oriented faces of a closed (possibly self-intersecting) mesh.
        queries: (N, 3) float points.
        threshold: winding-number level that separates inside from outside.
    """
    return winding_number(v, f, queries) > threshold


def winding_number_reference(
    v: np.ndarray,
    f: np.ndarray,
    queries: np.ndarray,
    *,
    chunk_size: int = DEFAULT_REFERENCE_PAIRS,
) -> np.ndarray:
    """Exact generalized winding numbers by brute force: Σ signed solid angles / 4π.

    Each face's solid angle uses the Van Oosterom–Strackee formula
    ``tan(Ω/2) = a·(b×c) / (|a||b||c| + (a·b)|c| + (b·c)|a| + (c·a)|b|)`` with a, b, c the face's
    corners relative to the query. Cost O(N·F); for tests and benchmarks only.

    Args:
        v: (V, 3) float vertices.
        f: (F, 3) int outward-oriented faces.
        queries: (N, 3) float points.
        chunk_size: (query, face) pairs evaluated at once (memory bound).

    Returns:
        (N,) float64 winding numbers.
    """
    v, f = _check_mesh(v, f)
    q = _check_queries(queries)
    corners = [v[f[:, k]].T.copy() for k in range(3)]  # 3 x (3, F): x, y, z rows per corner
    per_chunk = max(1, int(chunk_size) // len(f))
    out = np.zeros(len(q), dtype=np.float64)
    for start in range(0, len(q), per_chunk):  # chunks of queries, vectorised inside
        qc = q[start : start + per_chunk, :, None]  # (n, 3, 1)
        ax, ay, az = (corners[0][None] - qc).transpose(1, 0, 2)  # (n, F) each
        bx, by, bz = (corners[1][None] - qc).transpose(1, 0, 2)
        cx, cy, cz = (corners[2][None] - qc).transpose(1, 0, 2)
        la = np.sqrt(ax * ax + ay * ay + az * az)
        lb = np.sqrt(bx * bx + by * by + bz * bz)
        lc = np.sqrt(cx * cx + cy * cy + cz * cz)
        det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
        den = (
            la * lb * lc
            + (ax * bx + ay * by + az * bz) * lc
            + (bx * cx + by * cy + bz * cz) * la
            + (cx * ax + cy * ay + cz * az) * lb
        )
        out[start : start + per_chunk] = np.arctan2(det, den).sum(1) / (2.0 * np.pi)
    return out
