"""Surface constraints of the skinning solve (method §2.2–2.3): vertex normals, tangential gradients
of the body's weights, and the value/gradient samples (vertices plus area-uniform surface points).

Two gradient estimators: ``"lstsq"`` (default) fits ∇w in each vertex's tangent plane to the 1-ring
differences by least squares; ``"fite"`` reproduces the published ``lbs_surf_grad`` estimator, the
average of the directional differences projected on the frame t_x = n × (0, 0, 1), t_y = n × t_x,
which is about half the true gradient on an isotropic ring.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fite.errors import ConfigError
from fite.geometry.mesh import mesh_edges, vertex_normals
from fite.geometry.sampling import sample_surface
from fite.skinning.config import ESTIMATORS

FRAME_EPS = 1e-8  # method §2.2: below this |n × z| the frame falls back to t_x = (1, 0, 0)
LSTSQ_RIDGE = 1e-12  # relative ridge on the 2×2 normal matrix; only matters for degenerate rings


def tangent_frames(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Method §2.2 frame: t_x = normalize(n × (0,0,1)) (or (1,0,0) when degenerate), t_y = n × t_x."""
    tx = np.cross(n, np.array([0.0, 0.0, 1.0]))
    norm = np.linalg.norm(tx, axis=1, keepdims=True)
    tx = np.where(norm >= FRAME_EPS, tx / np.maximum(norm, FRAME_EPS), np.array([1.0, 0.0, 0.0]))
    return tx, np.cross(n, tx)


def surface_gradients(
    v: np.ndarray, faces: np.ndarray, w: np.ndarray, *, estimator: str = "lstsq"
) -> np.ndarray:
    """Tangential gradients of per-vertex weights.

    Args:
        v: (V, 3) float64 vertices (the canonical body).
        faces: (F, 3) int64 faces.
        w: (V, J) float64 weights.
        estimator: ``"lstsq"`` or ``"fite"`` (module docstring).

    Returns:
        (V, J, 3) float64 gradients per metre, with zero normal component.
    """
    if estimator not in ESTIMATORS:
        raise ConfigError(
            f"gradient estimator {estimator!r} is unknown; expected one of {', '.join(ESTIMATORS)}"
        )
    n = vertex_normals(v, faces)
    tx, ty = tangent_frames(n)
    e = mesh_edges(faces)
    src = np.concatenate([e[:, 0], e[:, 1]])  # each edge in both directions
    dst = np.concatenate([e[:, 1], e[:, 0]])
    d = v[dst] - v[src]  # (2E, 3)
    dw = w[dst] - w[src]  # (2E, J)
    a = np.stack([(d * tx[src]).sum(1), (d * ty[src]).sum(1)], axis=1)  # (2E, 2) in-plane offsets
    V = len(v)
    if estimator == "fite":
        length = np.linalg.norm(d, axis=1)
        safe = np.maximum(length, 1e-30)
        s = dw / safe[:, None]  # (2E, J) directional differences
        u = a / safe[:, None]  # (2E, 2) û projected on the frame
        K = np.bincount(src, minlength=V).astype(np.float64)
        coef = np.zeros((V, 2, w.shape[1]))
        np.add.at(coef, src, u[:, :, None] * s[:, None, :])
        coef /= np.maximum(K, 1)[:, None, None]
    else:
        AtA = np.zeros((V, 2, 2))
        np.add.at(AtA, src, a[:, :, None] * a[:, None, :])
        Atb = np.zeros((V, 2, w.shape[1]))
        np.add.at(Atb, src, a[:, :, None] * dw[:, None, :])
        ridge = LSTSQ_RIDGE * np.maximum(np.trace(AtA, axis1=1, axis2=2), 1e-30)
        AtA = AtA + ridge[:, None, None] * np.eye(2)
        coef = np.linalg.solve(AtA, Atb)  # (V, 2, J)
    return coef[:, 0, :, None] * tx[:, None, :] + coef[:, 1, :, None] * ty[:, None, :]


@dataclass(frozen=True)
class SurfaceConstraints:
    """Value and gradient targets at surface samples (vertices first, then area samples).

    Attributes:
        points: (N, 3) float64 positions, canonical frame, metres.
        normals: (N, 3) float64 unit normals.
        values: (N, J) float64 target weights.
        gradients: (N, J, 3) float64 tangential target gradients, per metre.
        num_vertices: how many leading rows are the mesh vertices.
        face_idx: (N,) face of each area sample (held-out samples only), else None.
    """

    points: np.ndarray
    normals: np.ndarray
    values: np.ndarray
    gradients: np.ndarray
    num_vertices: int
    face_idx: np.ndarray | None = None


def face_weight_gradients(v: np.ndarray, faces: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(F, J, 3) exact gradient of the linearly interpolated weights on each triangle (tangential),
    the independent reference for |∇_T w_body| in the normal-derivative check."""
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    n = np.cross(b - a, c - a)
    twice_area = np.maximum(np.linalg.norm(n, axis=1), 1e-30)[:, None]
    unit = n / twice_area
    basis = [np.cross(unit, e) / twice_area for e in (c - b, a - c, b - a)]  # ∇ of each barycentric
    return sum(w[faces[:, k]][:, :, None] * basis[k][:, None] for k in range(3))


def interpolate_on_faces(
    v: np.ndarray, faces: np.ndarray, w: np.ndarray, g: np.ndarray, num_points: int, *, seed: int
) -> SurfaceConstraints:
    """Area-uniform samples with barycentric weights and gradients (projected on the face plane)."""
    s = sample_surface(v, faces, num_points, rng=seed)
    tri = faces[s.face_idx]  # (N, 3)
    values = np.einsum("nk,nkj->nj", s.bary, w[tri])
    grads = np.einsum("nk,nkjd->njd", s.bary, g[tri])
    n = s.normals
    grads = grads - np.einsum("njd,nd->nj", grads, n)[:, :, None] * n[:, None, :]
    return SurfaceConstraints(s.points, n, values, grads, 0, s.face_idx)


def build_constraints(
    v: np.ndarray,
    faces: np.ndarray,
    w: np.ndarray,
    *,
    estimator: str,
    num_area_samples: int,
    seed: int = 0,
) -> SurfaceConstraints:
    """Vertices plus ``num_area_samples`` area-uniform points, each with a value and a gradient."""
    g = surface_gradients(v, faces, w, estimator=estimator)
    n = vertex_normals(v, faces)
    if num_area_samples <= 0:
        return SurfaceConstraints(v, n, w, g, len(v))
    extra = interpolate_on_faces(v, faces, w, g, num_area_samples, seed=seed)
    return SurfaceConstraints(
        np.concatenate([v, extra.points]),
        np.concatenate([n, extra.normals]),
        np.concatenate([w, extra.values]),
        np.concatenate([g, extra.gradients]),
        len(v),
    )
