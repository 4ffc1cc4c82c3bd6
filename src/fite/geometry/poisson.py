"""Screened Poisson reconstruction of oriented points into one closed mesh (method §5, §1.4).

FITE's evaluation meshes both ground-truth and predicted point sets with Poisson before measuring
(the published repository has no settings or script for it, method §5 "[missing]"), and closed scan
meshes for stage 1 come from the same step. fite uses MeshLab's screened Poisson (Kazhdan & Hoppe
2013) through pymeshlab, keeps the largest connected component and does NOT trim by density
(trimming opens holes, and stage 1 needs closed meshes). The result is checked to be watertight
and oriented outward.

This module is a leaf: it imports only numpy, pymeshlab, trimesh, ``fite._util``, ``fite.geometry.mesh`` and
``fite.errors``, so data importers and the synthetic generator can use it.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np
import trimesh

from fite._util.checks import check_finite, check_shape
from fite._util.deps import require
from fite.errors import MeshError
from fite.geometry.mesh import largest_component

log = logging.getLogger(__name__)

MIN_POINTS = 16
"""Fewer oriented points than this cannot define a closed surface worth reconstructing."""


@dataclass(frozen=True)
class PoissonSettings:
    """Screened Poisson parameters (pymeshlab ``generate_surface_reconstruction_screened_poisson``).

    The defaults are MeshLab's, except ``depth`` (9: about 2 mm cells over a 2 m body),
    ``preclean`` (on) and ``num_threads`` (1).
    """

    depth: int = 9
    """Maximum octree depth: the finest cell is ``scale * bbox / 2**depth``. 8 ≈ 4 mm, 10 ≈ 1 mm
    cells for a body; time and memory grow about 2x per level near the surface."""
    full_depth: int = 5
    """Depth up to which the octree is complete (pymeshlab ``fulldepth``)."""
    cg_depth: int = 0
    """Depth up to which a conjugate-gradient solver replaces the multigrid one (``cgdepth``)."""
    scale: float = 1.1
    """Ratio of the reconstruction cube to the points' bounding cube (``scale``)."""
    samples_per_node: float = 1.5
    """Minimum points per octree node: larger smooths noisy input (``samplespernode``; 1–5 for
    clean to noisy points)."""
    point_weight: float = 4.0
    """Screening weight that pulls the surface through the points (``pointweight``; 0 gives
    unscreened Poisson)."""
    iters: int = 8
    """Gauss-Seidel relaxations per multigrid level (``iters``)."""
    preclean: bool = True
    """Let MeshLab drop unreferenced points and points with zero normals first (``preclean``)."""
    keep_largest_component: bool = True
    """Keep only the connected component with the most faces (small floating blobs appear where
    normals are noisy)."""
    num_threads: int = 1
    """Threads for the solver (``threads``; MeshLab's default is 2). One by default: on 2 cores,
    2 threads were 1.7x faster on an idle machine but 5-15x slower when other processes used the
    cores (OpenMP spin-waits), measured in docs/dependencies.md."""

    def validate(self) -> PoissonSettings:
        """Raise ValueError on out-of-range settings; returns self."""
        if not 1 <= self.depth <= 16:
            raise ValueError(f"PoissonSettings.depth must be in 1..16, got {self.depth}")
        if not 0 <= self.full_depth <= self.depth:
            raise ValueError(
                f"PoissonSettings.full_depth must be in 0..depth, got {self.full_depth}"
            )
        if not (self.scale >= 1.0 and self.samples_per_node > 0 and self.point_weight >= 0):
            raise ValueError(
                "PoissonSettings needs scale >= 1, samples_per_node > 0 and point_weight >= 0, got "
                f"{self.scale}, {self.samples_per_node}, {self.point_weight}"
            )
        if self.iters < 1 or self.num_threads < 1 or self.cg_depth < 0:
            raise ValueError("PoissonSettings needs iters >= 1, num_threads >= 1, cg_depth >= 0")
        return self


def poisson_mesh(
    points: np.ndarray,
    normals: np.ndarray,
    settings: PoissonSettings = PoissonSettings(),  # frozen: a shared default is safe
) -> tuple[np.ndarray, np.ndarray]:
    """Reconstruct a watertight, outward-oriented, single-component mesh from oriented points.

    Args:
        points: (N, 3) float positions, metres.
        normals: (N, 3) float outward normals (any length > 0; rescaled to unit length).
        settings: the solver settings.

    Returns:
        v: (V, 3) float64 vertices.
        f: (F, 3) int64 faces, counter-clockwise seen from outside (positive signed volume).

    Raises:
        ShapeError, NonFiniteError: on malformed input.
        MeshError: when too few points arrive, or the reconstruction is empty or not watertight.
    """
    settings.validate()
    dims = check_shape("points", points, "N 3")
    check_shape("normals", normals, "N 3", dims=dims)
    p = np.ascontiguousarray(points, dtype=np.float64)
    n = np.array(normals, dtype=np.float64)
    check_finite("points", p)
    check_finite("normals", n)
    if len(p) < MIN_POINTS:
        raise MeshError(
            f"Poisson reconstruction: field 'points' has {len(p)} points; expected at least {MIN_POINTS}"
        )
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, length, out=np.zeros_like(n), where=length > 0)  # zero normals stay zero
    v, f = _run_pymeshlab(p, n, settings)
    if len(f) == 0:
        raise MeshError(
            f"Poisson reconstruction of {len(p)} points at depth {settings.depth} produced no faces"
        )
    if settings.keep_largest_component:
        v, f = largest_component(v, f, adjacency="edge", size="faces")
    return _check_closed(v, f, settings.depth)


GROWN_SCALES = (1.3, 1.6)
"""Reconstruction-cube scales tried after a surface that did not close (see ``closed_poisson_mesh``)."""


def grown_settings(settings: PoissonSettings, scales: tuple[float, ...] = GROWN_SCALES) -> list[PoissonSettings]:
    """``settings`` followed by copies with each larger reconstruction-cube ``scale``."""
    return [settings] + [dataclasses.replace(settings, scale=s) for s in scales if s > settings.scale]


def first_closed_mesh(
    points: np.ndarray, normals: np.ndarray, tries: list[PoissonSettings], *, log_level: int = logging.DEBUG
) -> tuple[np.ndarray, np.ndarray, int]:
    """``poisson_mesh`` with each of ``tries`` in turn until one closes → (v, f, index of that try).

    Raises:
        MeshError: when none closes (the last attempt's error).
    """
    for i, s in enumerate(tries):
        try:
            v, f = poisson_mesh(points, normals, s)
            return v, f, i
        except MeshError as e:
            if i + 1 == len(tries):
                raise
            log.log(log_level, "Poisson (depth %d, scale %.2f) did not close (%s); retrying (%d of %d)",
                    s.depth, s.scale, e, i + 1, len(tries) - 1)
    raise MeshError("Poisson reconstruction: no settings to try")


def closed_poisson_mesh(
    points: np.ndarray,
    normals: np.ndarray,
    settings: PoissonSettings = PoissonSettings(),
    *,
    scales: tuple[float, ...] = GROWN_SCALES,
) -> tuple[np.ndarray, np.ndarray]:
    """``poisson_mesh``, retried with a larger reconstruction cube while the surface does not close.

    Poisson closes an open hem (a skirt's, or a predicted point cloud's) with a dome that can bulge out
    of the cube (``scale`` × the points' extent); marching cubes then leaves boundary edges there. A
    larger cube (coarser cells, same depth) contains the dome. Measured on CMU frames of the long
    dress: every frame that failed at 1.1 closed at 1.3 or 1.6.

    Raises:
        MeshError: when no scale gives a closed mesh (the last attempt's error).
    """
    v, f, _ = first_closed_mesh(points, normals, grown_settings(settings, scales))
    return v, f


def _run_pymeshlab(
    p: np.ndarray, n: np.ndarray, s: PoissonSettings
) -> tuple[np.ndarray, np.ndarray]:
    pymeshlab = require("pymeshlab", feature="Poisson meshes")
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=p, v_normals_matrix=n))
    try:
        ms.generate_surface_reconstruction_screened_poisson(
            depth=s.depth,
            fulldepth=s.full_depth,
            cgdepth=s.cg_depth,
            scale=s.scale,
            samplespernode=s.samples_per_node,
            pointweight=s.point_weight,
            iters=s.iters,
            confidence=False,
            preclean=s.preclean,
            threads=s.num_threads,
        )
    except pymeshlab.PyMeshLabException as e:
        raise MeshError(
            f"Poisson reconstruction of {len(p)} points failed in pymeshlab: {e}"
        ) from e
    # Marching cubes on the implicit function can make the surface touch itself along an edge (four
    # faces on one edge) or at a vertex; splitting the shared vertices keeps the mesh closed.
    ms.meshing_repair_non_manifold_edges(method="Split Vertices")
    ms.meshing_repair_non_manifold_vertices(vertdispratio=0.0)
    m = ms.current_mesh()
    v = np.asarray(m.vertex_matrix(), dtype=np.float64)
    f = np.asarray(m.face_matrix(), dtype=np.int64)
    log.debug(
        "Poisson depth %d: %d points -> %d vertices, %d faces", s.depth, len(p), len(v), len(f)
    )
    return v, f


def _check_closed(v: np.ndarray, f: np.ndarray, depth: int) -> tuple[np.ndarray, np.ndarray]:
    """Check watertightness and consistent winding, and orient outward."""
    mesh = trimesh.Trimesh(v, f, process=False)
    edges = np.sort(mesh.edges, axis=1)
    _, edge_uses = np.unique(edges[:, 0] * (len(v) + 1) + edges[:, 1], return_counts=True)  # 1-D keys
    bad = int((edge_uses != 2).sum())
    if bad:
        raise MeshError(
            f"Poisson reconstruction at depth {depth} is not watertight: {bad} of {len(edge_uses)} "
            "edges are not shared by exactly two faces"
        )
    if not mesh.is_winding_consistent:
        raise MeshError(
            f"Poisson reconstruction at depth {depth} is not watertight: its faces are not "
            "consistently oriented"
        )
    if mesh.volume < 0:  # signed volume: negative when the faces point inward
        f = f[:, ::-1].copy()
    elif mesh.volume == 0:
        raise MeshError(f"Poisson reconstruction at depth {depth} encloses no volume")
    return v, f
