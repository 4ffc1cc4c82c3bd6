"""The diffused-skinning solve (method §2): body weights diffused into the canonical cube.

Energy per channel j, in PoissonRecon's unit-cube normalisation (cube side E mapped to 1):

    λ_v Σ_i ω_i (w(p_i) − w_ij)² + λ_g Σ_i ω_i |∇_u w(p_i) − E g_ij|² + λ_b ∫_[0,1]³ (Δ_u w)² du

Mapping to a cell-centred grid of resolution R in index units s = u·R (∇_u = R ∇_s, Δ_u = R² Δ_s,
du = ds / R³) and dividing by λ_v:

    Σ ω (Aw − v)² + (λ_g/λ_v) R² Σ ω |G w − h g|² + (λ_b/λ_v) R Σ_voxels (L̃ w)²

with A, G the trilinear value/gradient operators (``grid.py``), h = E/R and L̃ the 7-point graph
Laplacian with zero-flux faces. Every constraint point weighs ω = 1, as every input point does in
PointInterpolant, so the published ratio 1000 : 0.05 : 1 holds per point; our points are the
vertices plus ``area_samples_per_vertex`` (8) area-uniform samples per vertex, where FITE gives the
vertices only. What PoissonRecon does beyond that (its octree splatting, B-spline elements) we cannot
reproduce without the binary; the anchor we can compare is its 256³ surface error on this body,
0.0009, which this setting matches (0.00087); with one area sample per vertex and ω summing to the
vertex count the data term is half as strong against the bi-Laplacian (deviation 2 of method §2.4 in
docs/paper-mapping.md, with the measurements).

Solver: cascadic block PCG, coarse to fine (32³ → … → R³): the coarsest level is solved to a tight
tolerance, each finer level starts from the trilinear prolongation of the coarser solution and runs
a bounded number of Jacobi-PCG iterations. Channels are solved in chunks sharing one matrix.
"""

from __future__ import annotations

import logging
import math
import resource
import time
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from fite.body import SkinnedBody
from fite.skinning.cg import Level
from fite.skinning.config import SkinningConfig
from fite.skinning.field import SkinningField
from fite.skinning.grid import GridSpec, build_data_term, trilinear_corners
from fite.skinning.postprocess import clamp_and_fill
from fite.skinning.surface import (
    build_constraints,
    face_weight_gradients,
    interpolate_on_faces,
    surface_gradients,
)

log = logging.getLogger(__name__)

BYTES_PER_VOXEL_CHANNEL = 7 * 4  # float32 grids per channel: the whole grid, its upsampling, CG's 5


@dataclass(frozen=True)
class SolveStats:
    """What the solve measured (errors before renormalisation, on the clamped field).

    Attributes:
        seconds: wall time of the whole solve.
        cpu_seconds: CPU time of the process over the solve (all threads).
        peak_rss_gb: the process's peak resident memory so far, GB.
        levels: resolutions of the cascade.
        iterations: CG iterations per level, summed over chunks.
        residual: worst relative residual at the finest level.
        surface_error_vertices: mean |clamp(w_field) − w_body| over vertices and channels.
        surface_error_samples: the same at held-out area-uniform samples.
        normal_derivative_ratio: mean |∂w/∂n| / mean |∇_T w_body| over the surface: at the
            held-out area-uniform samples, trilinear gradient along the face normal against the
            exact gradient of the body's weights on the face (channels summed).
        normal_derivative_ratio_vertices: the same per vertex (vertex normals, least-squares
            gradients); a vertex mean over-weights densely meshed regions (Anny's head holds 31%
            of the vertices and 8% of the area).
        filled_voxels: voxels that took their nearest vertex's weights.
    """

    seconds: float
    cpu_seconds: float
    peak_rss_gb: float
    levels: tuple[int, ...]
    iterations: tuple[int, ...]
    residual: float
    surface_error_vertices: float
    surface_error_samples: float
    normal_derivative_ratio: float
    normal_derivative_ratio_vertices: float
    filled_voxels: int


@dataclass(frozen=True)
class SkinningResult:
    field: SkinningField
    stats: SolveStats


def peak_rss_gb() -> float:
    """Peak resident set size of this process, GB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def cascade_levels(R: int, coarsest: int) -> list[int]:
    """Resolutions coarse → fine, halving R while the result stays ≥ ``coarsest``."""
    levels = [R]
    while levels[-1] % 2 == 0 and levels[-1] // 2 >= coarsest:
        levels.append(levels[-1] // 2)
    return levels[::-1]


def level_box(spec: GridSpec, points: np.ndarray, margin: float) -> tuple[tuple[int, int], ...]:
    """((z0, z1), (y0, y1), (x0, x1)): voxels within ``margin`` of the points' bbox, plus the
    two-voxel frame and the trilinear support, clipped to the grid."""
    R = spec.resolution
    lo = np.floor(spec.to_index(points.min(0) - margin)).astype(int) - 3
    hi = np.ceil(spec.to_index(points.max(0) + margin)).astype(int) + 4
    lo, hi = np.clip(lo, 0, R), np.clip(hi, 0, R)
    return tuple((int(lo[a]), int(hi[a])) for a in (2, 1, 0))


def _chunk_size(cfg: SkinningConfig, R: int, J: int) -> int:
    if cfg.chunk_channels > 0:
        return min(cfg.chunk_channels, J)
    fit = max(1, int(cfg.memory_budget_gb * 1e9 // (BYTES_PER_VOXEL_CHANNEL * R**3)))
    n_chunks = math.ceil(J / min(fit, J))
    return math.ceil(J / n_chunks)


def sample_grid(grid: np.ndarray, spec: GridSpec, points: np.ndarray):
    """Trilinear values (N, J) and gradients (N, J, 3), per metre, of a (J, R, R, R) grid."""
    flat, w, dw = trilinear_corners(spec.to_index(points), spec.resolution)
    g = grid.reshape(grid.shape[0], -1)
    vals = g[:, flat]  # (J, N, 8)
    value = np.einsum("jnk,nk->nj", vals, w)
    grad = np.einsum("jnk,nkd->njd", vals, dw) / spec.spacing
    return value, grad


def _normal_ratio(grad: np.ndarray, normals: np.ndarray, grad_true: np.ndarray) -> float:
    """mean Σ_j |∂w_j/∂n| / mean Σ_j |∇_T w_body,j| for (N, J, 3) field and body gradients."""
    dn = np.abs(np.einsum("njd,nd->nj", grad, normals)).sum(1)
    return float(dn.mean() / max(np.linalg.norm(grad_true, axis=2).sum(1).mean(), 1e-30))


def solve_skinning_field(
    body: SkinnedBody, cfg: SkinningConfig | None = None, *, progress: bool = False
) -> SkinningResult:
    """Diffuse the body's skinning weights into the canonical cube (method §2).

    Args:
        body: the body; its canonical (Da-)pose mesh is LBS of the rest mesh at
            ``canonical_pose(cfg.leg_angle_deg)``, its weights are the vertex targets.
        cfg: solve settings.
        progress: show a progress bar over chunks × levels.

    Returns:
        The field (clamped to [0, 1], renormalised, on the body's device) and its statistics.
    """
    cfg = (cfg or SkinningConfig()).validate()
    t0, c0 = time.perf_counter(), time.process_time()
    device = body.vertices.device
    backend = cfg.backend if cfg.backend != "auto" else ("torch" if device.type == "cuda" else "numba")
    pose = body.canonical_pose(cfg.leg_angle_deg)
    v_c = body.posed_vertices(pose).detach().cpu().numpy().astype(np.float64)
    faces = body.faces.detach().cpu().numpy().astype(np.int64)
    w_body = body.weights.detach().cpu().numpy().astype(np.float64)
    V, J = w_body.shape
    cons = build_constraints(
        v_c, faces, w_body, estimator=cfg.gradient_estimator,
        num_area_samples=int(round(cfg.area_samples_per_vertex * V)), seed=cfg.seed,
    )
    omega = np.full(len(cons.points), 1.0 if cfg.unit_sample_weights else V / len(cons.points))
    spec = GridSpec.around(v_c, cfg.resolution)
    levels = cascade_levels(cfg.resolution, min(cfg.coarsest_resolution, cfg.resolution))
    grad_factor = cfg.gradient_weight / cfg.value_weight
    reg_factor = cfg.bilaplacian_weight / cfg.value_weight
    systems = []
    for R in levels:
        s = spec.with_resolution(R)
        data = build_data_term(
            s, cons.points, cons.values, cons.gradients, omega,
            value_weight=1.0, gradient_weight=grad_factor * R**2,
        )
        margin = cfg.box_margin * 2 ** (len(levels) - 1 - len(systems))
        box = None if len(systems) == 0 else level_box(s, cons.points, margin)
        systems.append(Level(R, data, reg_factor * R, box=box, backend=backend, device=device))
    log.debug("data term: %d samples, band %d voxels at R=%d", len(omega), len(data.voxels), R)
    chunk = _chunk_size(cfg, cfg.resolution, J)
    R = cfg.resolution
    out = np.zeros((J, R, R, R), dtype=np.float32)
    iterations = [0] * len(levels)
    residual = 0.0
    chunks = [slice(a, min(a + chunk, J)) for a in range(0, J, chunk)]
    bar = tqdm(total=len(chunks) * len(levels), disable=not progress, desc="skinning", unit="level")
    for sl in chunks:
        full = None
        for li, level in enumerate(systems):
            if full is None:
                full = level.zeros(sl.stop - sl.start, full=True)
            else:
                full = level.prolong(full)
            first, last = li == 0, li == len(systems) - 1
            if first and cfg.coarse_direct:
                rep = level.solve_direct(full, sl)
            else:
                rep = level.solve_in_place(
                    full, sl,
                    tol=cfg.coarse_tolerance if first else cfg.fine_tolerance,
                    max_iterations=cfg.coarse_max_iterations if first
                    else (cfg.finest_max_iterations if last else cfg.fine_max_iterations),
                )
            iterations[li] += rep.iterations
            if last:
                residual = max(residual, rep.relative_residual)
            bar.update(1)
        out[sl] = full.detach().cpu().numpy() if isinstance(full, torch.Tensor) else full
        del full
    bar.close()
    # errors before renormalisation, on the clamped field (the surface error the field is held to)
    np.clip(out, 0.0, 1.0, out=out)
    held = interpolate_on_faces(v_c, faces, w_body, cons.gradients[:V], V, seed=cfg.seed + 1)
    val_v, grad_v = sample_grid(out, spec, v_c)
    val_s, grad_s = sample_grid(out, spec, held.points)
    g_face = face_weight_gradients(v_c, faces, w_body)[held.face_idx]
    ratio = _normal_ratio(grad_s, held.normals, g_face)
    ratio_v = _normal_ratio(grad_v, cons.normals[:V], surface_gradients(v_c, faces, w_body, estimator="lstsq"))
    filled = clamp_and_fill(out, spec, v_c, w_body, eps=cfg.empty_eps)
    stats = SolveStats(
        seconds=time.perf_counter() - t0,
        cpu_seconds=time.process_time() - c0,
        peak_rss_gb=peak_rss_gb(),
        levels=tuple(levels),
        iterations=tuple(iterations),
        residual=residual,
        surface_error_vertices=float(np.abs(val_v - w_body).mean()),
        surface_error_samples=float(np.abs(val_s - held.values).mean()),
        normal_derivative_ratio=ratio,
        normal_derivative_ratio_vertices=ratio_v,
        filled_voxels=filled,
    )
    lo, hi = v_c.min(0), v_c.max(0)
    field = SkinningField(
        grid=torch.from_numpy(out).to(device),
        bbox=torch.from_numpy(np.stack([lo, hi])).to(device),
        canonical_pose=pose.detach().to(torch.float64),
        body_hash=body.hash,
        leg_angle_deg=float(cfg.leg_angle_deg),
        joint_names=tuple(body.joint_names),
    )
    log.info(
        "skinning %d³ × %d channels: %.1f s, peak RSS %.2f GB, surface error %.5f (vertices) "
        "%.5f (held-out), |dw/dn| ratio %.3f", R, J, stats.seconds, stats.peak_rss_gb,
        stats.surface_error_vertices, stats.surface_error_samples, ratio,
    )
    return SkinningResult(field, stats)
