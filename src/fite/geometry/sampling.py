"""Area-uniform surface sampling of triangle meshes with face normals (method §5, §1.4), seeded."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fite._util.checks import check_shape
from fite.errors import MeshError


@dataclass(frozen=True)
class SurfaceSamples:
    """Points sampled on a mesh.

    Attributes:
        points: (N, 3) float64 positions.
        normals: (N, 3) float64 unit normals of the faces they lie on (outward for outward faces).
        face_idx: (N,) int64 face of each point.
        bary: (N, 3) float64 barycentric coordinates in that face.
    """

    points: np.ndarray
    normals: np.ndarray
    face_idx: np.ndarray
    bary: np.ndarray


def face_areas_normals(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F,) areas and (F, 3) unit normals (zero for degenerate faces) of a triangle mesh."""
    tri = v[f]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(cross, axis=1)
    normals = np.divide(cross, norm[:, None], out=np.zeros_like(cross), where=norm[:, None] > 0)
    return 0.5 * norm, normals


def sample_surface(
    v: np.ndarray, f: np.ndarray, num_points: int, *, rng: np.random.Generator | int | None = 0
) -> SurfaceSamples:
    """Draw ``num_points`` points uniformly by area, with their face normals.

    Args:
        v: (V, 3) float vertices.
        f: (F, 3) int faces.
        num_points: how many points (fixed count).
        rng: a Generator or a seed; the same seed gives the same points.

    Raises:
        MeshError: when the mesh has no area.
    """
    v = np.asarray(v, dtype=np.float64)
    f = np.asarray(f, dtype=np.int64)
    check_shape("vertices", v, "V 3")
    check_shape("faces", f, "F 3")
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    areas, normals = face_areas_normals(v, f)
    total = areas.sum()
    if not total > 0:
        raise MeshError(f"cannot sample a mesh with zero area ({len(f)} faces)")
    cdf = np.cumsum(areas)
    face_idx = np.searchsorted(cdf, rng.random(num_points) * cdf[-1], side="right")
    face_idx = np.minimum(face_idx, len(f) - 1)
    r1 = np.sqrt(rng.random(num_points))
    r2 = rng.random(num_points)
    bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    tri = v[f[face_idx]]  # (N, 3, 3)
    points = (bary[:, :, None] * tri).sum(1)
    return SurfaceSamples(points, normals[face_idx], face_idx, bary)
