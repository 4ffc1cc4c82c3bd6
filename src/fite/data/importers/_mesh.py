"""Mesh steps of the importers: welding seams, closing open meshes by Poisson, sampling, sanity checks.

Stage 1 needs closed scans (method §1.4); screened Poisson (``fite.geometry.poisson``) closes point sets
and open meshes. Importers call these through :func:`fite.data.importers._layout.write_subject`'s
per-frame callbacks.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from fite.body import SkinnedBody
from fite.data.frame import ScanFrame
from fite.errors import MeshError
from fite.geometry.knn import KDTree
from fite.geometry.mesh import boundary_edge_count
from fite.geometry.sampling import sample_surface

if TYPE_CHECKING:
    from fite.data.importers._layout import ImportSettings

CLOSE_SAMPLES = 100_000  # oriented points drawn on an open mesh before Poisson closes it


def weld_vertices(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices at exactly equal positions (OBJ UV seams) and drop faces that collapse."""
    uniq, inverse = np.unique(v, axis=0, return_inverse=True)
    f2 = inverse.reshape(-1)[f]
    keep = (f2[:, 0] != f2[:, 1]) & (f2[:, 1] != f2[:, 2]) & (f2[:, 0] != f2[:, 2])
    return uniq, f2[keep]


def closed_mesh(
    v: np.ndarray, f: np.ndarray, *, settings: ImportSettings, where: str, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, bool]:
    """The mesh itself when it is closed (after welding seams), else its Poisson closure.

    Returns:
        (V', 3) float64 vertices, (F', 3) int64 faces, and whether Poisson made them.

    Raises:
        MeshError: the mesh is open and ``settings.close`` is off, or Poisson left it open.
    """
    if boundary_edge_count(f) == 0:
        return v, f, False
    boundary = boundary_edge_count(f)
    vw, fw = weld_vertices(v, f)
    if boundary_edge_count(fw) == 0:
        return vw, fw, False
    if not settings.close:
        raise MeshError(
            f"{where}: the scan mesh is open ({boundary} boundary edges); stage 1 needs closed "
            "scans, so rerun with --close to close it by screened Poisson "
            f"(--poisson-depth, now {settings.poisson_depth})"
        )
    s = sample_surface(v, f, CLOSE_SAMPLES, rng=rng)
    vp, fp = poisson_points(s.points, s.normals, depth=settings.poisson_depth, where=where)
    return vp, fp, True


def poisson_points(
    points: np.ndarray, normals: np.ndarray, *, depth: int, where: str
) -> tuple[np.ndarray, np.ndarray]:
    """Screened Poisson (fite.geometry.poisson) of oriented points -> a closed mesh, or MeshError."""
    from fite.geometry.poisson import PoissonSettings, poisson_mesh

    v, f = poisson_mesh(np.asarray(points, np.float64), np.asarray(normals, np.float64),
                        PoissonSettings(depth=depth))
    v, f = np.asarray(v, np.float64), np.asarray(f, np.int64)
    boundary = boundary_edge_count(f) if len(f) else -1
    if boundary != 0:
        raise MeshError(
            f"{where}: Poisson reconstruction (depth {depth}) gave "
            + ("no faces" if boundary < 0 else f"an open mesh ({boundary} boundary edges)")
        )
    return v, f


def sample_points(v, f, settings: ImportSettings, rng) -> tuple[np.ndarray, np.ndarray]:
    s = sample_surface(v, f, settings.num_points, rng=rng)
    return s.points.astype(np.float32), s.normals.astype(np.float32)


def body_to_scan_mm(body: SkinnedBody, frame: ScanFrame) -> float:
    """Mean distance (mm) from the posed body's vertices to the nearest scan vertex or sample (a sanity check)."""
    pose = torch.from_numpy(np.asarray(frame.pose, np.float64))
    transl = torch.from_numpy(np.asarray(frame.transl, np.float64))
    x_w = body.posed_vertices(pose, transl).numpy()
    target = np.concatenate([frame.scan_v, frame.scan_pc])  # vertices and samples: a dense proxy
    d, _ = KDTree(target).query(x_w, k=1)
    return float(np.mean(d) * 1000.0)
