"""A simulated multi-view scanner: the outer visible surface of posed body + garments.

Ray casting from many directions is an orthographic z-buffer rasterisation (:mod:`fite.geometry.raster`)
of all meshes together, from ``num_views`` directions spread evenly (a Fibonacci spiral) over the
spherical zone ``min_elevation_deg..max_elevation_deg`` (a booth sees neither straight up from the
floor nor far under the subject). Every covered pixel whose nearest surface is seen from its outer
side gives one point (barycentric interpolation) with that face's normal, which then faces the
camera. A pixel that sees a face from behind (the inside of an open garment sheet, or the inside of
the body through the openings left where skin is hidden) blocks the ray but gives no point, so thin
sheets never carry opposite normals. Points of the uncovered meshes (the skin) that lie inside the
clothes (generalized winding number of the union of garments above ``enclosed_winding``: thighs seen
from below through a skirt's hem) are dropped too, so the scan is the clothed volume and a skirt
never opens between the legs. The views' points are merged on a voxel grid (mean position and
normal per cell), closed by screened Poisson (:func:`fite.geometry.poisson.poisson_mesh`) into one
watertight component and sampled (:func:`fite.geometry.sampling.sample_surface`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import igl
import numpy as np

from fite._util.checks import check_finite, check_shape
from fite.errors import ConfigError, MeshError
from fite.geometry.poisson import PoissonSettings, first_closed_mesh, grown_settings
from fite.geometry.raster import rasterize_triangles
from fite.geometry.sampling import face_areas_normals, sample_surface
from fite.viz.camera import Framing, View, project

__all__ = ["ScannerSettings", "ScanResult", "scanner_views", "scan_visible_surface", "scan_frame"]

log = logging.getLogger(__name__)

_first_attempt: dict = {}
"""Per process: the cube-growing attempt (0-2) to start from for given Poisson settings. An outfit
whose open hem needed a larger cube once (long dresses) mostly needs it on the next frames too, so
its later frames start there instead of paying a failed solve each (22 of 60 long-dress CMU frames
retried before)."""
GOLDEN_ANGLE_DEG = 180.0 * (3.0 - math.sqrt(5.0))  # azimuth step of the Fibonacci spiral


@dataclass(frozen=True)
class ScannerSettings:
    """How the simulated scanner sees and closes a frame."""

    num_views: int = 32
    """View directions, spread evenly over the elevation zone (Fibonacci spiral)."""
    min_elevation_deg: float = -45.0
    """Lowest camera elevation (negative looks up from below)."""
    max_elevation_deg: float = 80.0
    """Highest camera elevation (90 would look straight down)."""
    pixel_m: float = 0.004
    """Pixel size, metres: the sample spacing on a surface facing the camera. Keep it below the
    Poisson cell (depth 8 over a ~2 m body ≈ 9 mm)."""
    voxel_m: float | None = 0.008
    """Merge cell of the de-duplication grid, metres (None: ``pixel_m``). 8 mm: about the depth-8
    Poisson cell of a crouching body (≈ 1.2 m cube / 256 ≈ 4.7 mm) to a standing one (≈ 8 mm); on a
    CMU frame it gives 3.6x fewer points than 4 mm and ~17% less Poisson time, with the scan as close
    to the true surface (mean 2.94 vs 2.88 mm, with ``samples_per_node`` 1)."""
    min_cos: float = 0.08
    """Hits at grazing angles (|cos| between ray and normal below this) give no point, as a real
    scanner's are too noisy to keep."""
    back_faces: str = "drop"
    """A face seen from behind: ``drop`` (blocks, gives no point) or ``flip`` (a point whose normal
    is turned towards the camera)."""
    enclosed_winding: float = 0.6
    """Skin points where the winding number of the garments exceeds this are inside the clothes and
    dropped (1 deep inside, ~0.5 in a hem's plane); None keeps them."""
    jitter_views: bool = True
    """Turn the whole view set by a random azimuth per frame (from ``rng``), so that pixel grids do
    not align with the same body features in every frame."""
    num_points: int = 40000
    """Points sampled on the closed scan (``scan_pc``/``scan_n``)."""
    poisson: PoissonSettings = field(default_factory=lambda: PoissonSettings(
        depth=8, full_depth=4, iters=4, samples_per_node=1.0, num_threads=1))
    """Screened Poisson settings: depth 8 (the cpu-small preset's); single-threaded (frames run in
    parallel processes instead); full depth 4 and 4 relaxations instead of MeshLab's 5 and 8: 23%
    less CPU on a CMU pose, mesh within 10 µm (mean) of the one the MeshLab defaults give; 1 point per
    node (the merged points are already one per ~cell, noise-free)."""

    def validate(self) -> ScannerSettings:
        """Raise ConfigError on out-of-range settings; returns self."""
        lo, hi = self.min_elevation_deg, self.max_elevation_deg
        if not (self.num_views >= 1 and -90 <= lo <= hi <= 90):
            raise ConfigError(f"scanner: num_views={self.num_views}, elevations {lo}..{hi}; expected "
                              "num_views ≥ 1 and −90 ≤ min ≤ max ≤ 90 degrees")
        if not (0 < self.pixel_m < 0.1 and (self.voxel_m is None or 0 < self.voxel_m < 0.1)):
            raise ConfigError(f"scanner: pixel_m={self.pixel_m}, voxel_m={self.voxel_m}; expected "
                              "sizes in (0, 0.1) metres")
        if self.back_faces not in ("drop", "flip") or not 0 <= self.min_cos < 1:
            raise ConfigError(f"scanner: back_faces={self.back_faces!r}, min_cos={self.min_cos}; "
                              "expected 'drop'|'flip' and 0 ≤ min_cos < 1")
        if self.num_points < 1:
            raise ConfigError(f"scanner: num_points={self.num_points}; expected a positive count")
        self.poisson.validate()
        return self


@dataclass(frozen=True)
class ScanResult:
    """One closed scan (world frame, metres).

    Attributes:
        scan_v: (Nv, 3) float64 vertices of the watertight, single-component Poisson mesh.
        scan_f: (Nf, 3) int64 faces, outward.
        scan_pc: (Np, 3) float32 points sampled on it.
        scan_n: (Np, 3) float32 unit face normals at scan_pc.
        num_raw_points: visible-surface points before Poisson (after de-duplication).
        timings: seconds per stage: ``ray_casting``, ``poisson``, ``sampling``.
    """

    scan_v: np.ndarray
    scan_f: np.ndarray
    scan_pc: np.ndarray
    scan_n: np.ndarray
    num_raw_points: int
    timings: dict[str, float]


def scanner_views(settings: ScannerSettings, *, azimuth_offset_deg: float = 0.0) -> list[View]:
    """The view directions: a Fibonacci spiral over the zone between the two elevations.

    Heights ``sin(elevation)`` are evenly spaced (equal areas of the zone), azimuths advance by the
    golden angle.
    """
    lo, hi = (math.sin(math.radians(a)) for a in (settings.min_elevation_deg, settings.max_elevation_deg))
    K = settings.num_views
    views = []
    for k in range(K):  # a loop over a few dozen views
        s = lo + (hi - lo) * (k + 0.5) / K
        az = (azimuth_offset_deg + k * GOLDEN_ANGLE_DEG) % 360.0
        views.append(View(az, math.degrees(math.asin(s)), 0.0, f"scan{k}"))
    return views


def _combine(meshes: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    vs, fs, owner, offset = [], [], [], 0
    for i, (v, f) in enumerate(meshes):
        v = np.asarray(v, dtype=np.float64)
        f = np.asarray(f, dtype=np.int64)
        check_shape(f"meshes[{i}] vertices", v, "V 3")
        check_shape(f"meshes[{i}] faces", f, "F 3")
        check_finite(f"meshes[{i}] vertices", v)
        if len(f) and (f.min() < 0 or f.max() >= len(v)):
            raise MeshError(f"meshes[{i}]: faces index outside [0, {len(v)})")
        vs.append(v)
        fs.append(f + offset)
        owner.append(np.full(len(f), i, dtype=np.int64))
        offset += len(v)
    return np.concatenate(vs), np.concatenate(fs), np.concatenate(owner)


def _cast_view(V: np.ndarray, F: np.ndarray, fn: np.ndarray, view: View, s: ScannerSettings):
    """Points, normals and face ids seen in one view (front faces only unless ``flip``)."""
    R = view.rotation()
    q = V @ R.T  # (V, 3) view coordinates
    lo, hi = q[:, :2].min(0), q[:, :2].max(0)
    center = 0.5 * (lo + hi) @ R[:2]  # world point at the picture's centre
    W, H = (int(math.ceil((hi[i] - lo[i]) / s.pixel_m)) + 2 for i in range(2))
    frags = rasterize_triangles(project(V, view, Framing(center, 1.0 / s.pixel_m), (H, W)), F, (H, W))
    mask = frags.pix_to_face >= 0
    fid = frags.pix_to_face[mask]  # (P,)
    bary = frags.bary[mask]  # (P, 3)
    cos = fn[fid] @ R[2]  # > 0: the face's outer side looks at the camera
    keep = np.abs(cos) >= s.min_cos
    if s.back_faces == "drop":
        keep &= cos > 0
    fid, bary, cos = fid[keep], bary[keep], cos[keep]
    points = np.einsum("pk,pkc->pc", bary, V[F[fid]])
    normals = fn[fid] * np.sign(cos)[:, None]
    return points, normals, fid


def _voxel_merge(p: np.ndarray, n: np.ndarray, owner: np.ndarray, size: float):
    """Mean point and normal per occupied voxel (owner: the lowest mesh index in the cell)."""
    key = np.floor((p - p.min(0)) / size).astype(np.int64)  # (P, 3)
    dims = key.max(0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    uniq, inv = np.unique(flat, return_inverse=True)
    count = np.bincount(inv, minlength=len(uniq)).astype(np.float64)
    pm = np.stack([np.bincount(inv, p[:, c], len(uniq)) for c in range(3)], 1) / count[:, None]
    nm = np.stack([np.bincount(inv, n[:, c], len(uniq)) for c in range(3)], 1)
    length = np.linalg.norm(nm, axis=1)
    ok = length > 1e-6 * count  # opposite normals in one cell cancel: no reliable orientation
    om = np.full(len(uniq), np.iinfo(np.int64).max)
    np.minimum.at(om, inv, owner)
    return pm[ok], nm[ok] / length[ok, None], om[ok]


def scan_visible_surface(
    meshes: Sequence[tuple[np.ndarray, np.ndarray]],
    settings: ScannerSettings = ScannerSettings(),  # frozen: a shared default is safe
    rng: np.random.Generator | int | None = 0,
    *,
    covers: Sequence[bool] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Oriented points of the outer visible surface of several meshes seen together.

    Args:
        meshes: ``(v, faces)`` pairs: (V, 3) float world vertices, metres; (F, 3) int faces,
            counter-clockwise seen from outside (open sheets allowed).
        settings: the scanner.
        rng: a Generator or a seed (the views' azimuth jitter).
        covers: one flag per mesh: True for clothing; points of the other meshes that lie inside the
            union of the clothing are dropped (see ``ScannerSettings.enclosed_winding``). Default:
            every mesh but the first.

    Returns:
        points: (N, 3) float64 de-duplicated surface points.
        normals: (N, 3) float64 unit normals, towards the outside (the cameras that saw them).

    Raises:
        MeshError: malformed meshes, or nothing visible.
    """
    settings.validate()
    if not meshes:
        raise MeshError("scanner: expected at least one mesh")
    covers = [i > 0 for i in range(len(meshes))] if covers is None else list(covers)
    if len(covers) != len(meshes):
        raise ConfigError(f"scanner: {len(covers)} cover flags for {len(meshes)} meshes")
    V, F, face_owner = _combine(meshes)
    _, fn = face_areas_normals(V, F)  # (F, 3) unit face normals
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    offset = float(rng.uniform(0, 360)) if settings.jitter_views else 0.0
    parts = [_cast_view(V, F, fn, view, settings) for view in scanner_views(settings, azimuth_offset_deg=offset)]
    p = np.concatenate([x[0] for x in parts])
    n = np.concatenate([x[1] for x in parts])
    owner = face_owner[np.concatenate([x[2] for x in parts])]
    if len(p) == 0:
        raise MeshError(f"scanner: no surface visible in {settings.num_views} views")
    p, n, owner = _voxel_merge(p, n, owner, settings.voxel_m or settings.pixel_m)
    cover_ids = [i for i, c in enumerate(covers) if c]
    if settings.enclosed_winding is not None and cover_ids:
        cv, cf, _ = _combine([meshes[i] for i in cover_ids])
        skin = ~np.isin(owner, cover_ids)
        w = igl.fast_winding_number(cv, cf, p[skin])  # (S,) winding of the clothes at skin points
        drop = np.flatnonzero(skin)[w > settings.enclosed_winding]
        keep = np.ones(len(p), dtype=bool)
        keep[drop] = False
        p, n = p[keep], n[keep]
    return p, n


def _closed_poisson(p: np.ndarray, n: np.ndarray, poisson: PoissonSettings) -> tuple[np.ndarray, np.ndarray]:
    """Poisson, retried when the surface does not close (``fite.geometry.poisson.first_closed_mesh``,
    which also guarantees one watertight component). The usual cause is an open hem: Poisson closes
    it with a dome that can bulge out of the reconstruction cube (1.1 × the points' extent), where
    marching cubes leaves boundary edges (measured on CMU frames of the long dress). So the retries
    grow the cube (1.3×, then 1.6×), then go one level coarser (logged). A larger cube that was
    needed once is where the next frames start (``_first_attempt``)."""
    grown = grown_settings(poisson)
    tries = grown + [dataclasses.replace(grown[-1], depth=max(1, poisson.depth - 1))]
    start = _first_attempt.get(poisson, 0)
    v, f, i = first_closed_mesh(p, n, tries[start:], log_level=logging.WARNING)
    if start + i < len(grown):  # the coarser depth stays a per-frame last resort
        _first_attempt[poisson] = start + i
    return v, f


def scan_frame(
    meshes: Sequence[tuple[np.ndarray, np.ndarray]],
    settings: ScannerSettings = ScannerSettings(),
    rng: np.random.Generator | int | None = 0,
    *,
    covers: Sequence[bool] | None = None,
) -> ScanResult:
    """Scan the meshes (:func:`scan_visible_surface`), close by Poisson, sample the closed mesh.

    Raises:
        MeshError: nothing visible, or a Poisson mesh that is not watertight or not one component.
    """
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    t0 = time.perf_counter()
    p, n = scan_visible_surface(meshes, settings, rng, covers=covers)
    t1 = time.perf_counter()
    v, f = _closed_poisson(p, n, settings.poisson)
    t2 = time.perf_counter()
    samples = sample_surface(v, f, settings.num_points, rng=rng)
    t3 = time.perf_counter()
    return ScanResult(v, f.astype(np.int64), samples.points.astype(np.float32),
                      samples.normals.astype(np.float32), len(p),
                      {"ray_casting": t1 - t0, "poisson": t2 - t1, "sampling": t3 - t2})
