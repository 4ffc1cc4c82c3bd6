"""Raw scans without poses: read, put in fite's frame (Y up, metres), fit a body, write a subject.

``fite import scans DIR --fit-body`` reads every ``.ply``/``.obj`` in DIR (meshes, open or closed, or
point clouds with or without normals, any vertex order), detects or takes the up axis and the units,
fits one body shape and a pose per frame (:mod:`fite.data.importers.body_fit`) and writes the subject
folder: the fitted body, frames with the fitted pose and the scan in the subject's frame, per-frame
fit residuals in ``subject.json`` and a contact sheet of each frame's body inside its translucent scan.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from fite._util.owned import owned_folder
from fite.body import axis_angle_to_matrix
from fite.data.frame import ScanFrame
from fite.data.importers._layout import (
    DEFAULT_SETTINGS,
    DEFAULT_SPLIT,
    IMPORT_KIND,
    ImportResult,
    ImportSettings,
    SourceFrame,
    SplitSpec,
    write_subject,
)
from fite.data.importers._mesh import closed_mesh, poisson_points
from fite.data.importers.body_fit import (
    DEFAULT_BODY_FIT,
    BodyFit,
    BodyFitSettings,
    FitScan,
    fit_body,
)
from fite.data.importers.scans import mesh_files
from fite.data.subject import INFO_FILE
from fite.errors import DataError
from fite.geometry.knn import KDTree
from fite.geometry.sampling import sample_surface
from fite.viz import save_png

__all__ = ["RawScan", "read_raw_scan", "detect_frame", "to_fit_scan", "isolated_points",
           "import_raw_scans", "fit_contact_sheet", "UP_AXES", "UNITS", "SHEET_FILE"]

UP_AXES = ("y", "z")
UNITS = {"m": 1.0, "mm": 1e-3}
SHEET_FILE = "body_fit.png"
"""The contact sheet of the fit, in the subject folder."""
FIT_SAMPLES = 20_000
"""Oriented points drawn on each scan for the fit."""
ISOLATED_K = 8
ISOLATED_FACTOR = 3.0
"""A fit point is dropped as a stray when its mean distance to its 8 nearest neighbours is over 3× the
scan's median (a uniform sampling's spread varies far less; stray points sit centimetres from any other)."""
PERSON_M = (0.5, 2.6)
"""Heights (metres) a scanned person may have: what unit detection accepts."""
_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # (x, y, z) z-up -> (x, z, -y) y-up


@dataclass(frozen=True)
class RawScan:
    """One raw scan as read: (V, 3) float64 vertices, (F, 3) int64 faces or None (a point cloud), and
    (V, 3) normals or None."""

    name: str
    path: Path
    vertices: np.ndarray
    faces: np.ndarray | None
    normals: np.ndarray | None


def read_raw_scan(path: Path) -> RawScan:
    """A mesh or point cloud file, vertex order kept; DataError naming the file when it is unusable."""
    import trimesh

    try:
        obj = trimesh.load(path, process=False)
    except Exception as e:  # trimesh raises many kinds for bad files
        raise DataError(f"{path}: not a readable mesh or point cloud ({type(e).__name__}: {e})") from e
    if isinstance(obj, trimesh.Scene):
        geoms = list(obj.geometry.values())
        if len(geoms) != 1:
            raise DataError(f"{path}: holds {len(geoms)} objects; expected one scan")
        obj = geoms[0]
    v = np.asarray(getattr(obj, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(obj.faces, dtype=np.int64) if isinstance(obj, trimesh.Trimesh) and len(obj.faces) else None
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 100:
        raise DataError(f"{path}: {len(v)} points; expected a scan of at least 100 points")
    if not np.isfinite(v).all():
        raise DataError(f"{path}: vertices contain NaN or Inf")
    if faces is not None and (faces.min() < 0 or faces.max() >= len(v)):
        raise DataError(f"{path}: faces index outside the {len(v)} vertices")
    normals = None
    if faces is None:
        raw = obj.metadata.get("_ply_raw", {}).get("vertex", {}).get("data") if hasattr(obj, "metadata") else None
        if raw is not None and all(k in raw.dtype.names for k in ("nx", "ny", "nz")):
            normals = np.stack([raw["nx"], raw["ny"], raw["nz"]], 1).astype(np.float64)
            if not np.isfinite(normals).all():
                normals = None
    return RawScan(path.stem, path, v, faces, normals)


def detect_frame(scans: list[RawScan], *, up: str | None = None, units: str | None = None) -> tuple[np.ndarray, float, dict]:
    """The rotation (3, 3) to Y up and the scale to metres shared by every scan, and what was decided.

    Up: the given axis, else whichever of y and z spans more in most scans (a standing person).
    Units: the given ones, else metres when the up extent is a person's height in metres and
    millimetres when it is one in millimetres.
    """
    ext = np.stack([np.ptp(s.vertices, axis=0) for s in scans])  # (F, 3)
    if up is None:
        up = "z" if np.median(ext[:, 2]) > 1.15 * np.median(ext[:, 1]) else "y"
        up_how = "detected"
    else:
        up_how = "given"
    if up not in UP_AXES:
        raise DataError(f"--up {up}: expected one of {', '.join(UP_AXES)}")
    R = np.eye(3) if up == "y" else _Z_UP
    height = float(np.median(ext[:, 1 if up == "y" else 2]))
    if units is None:
        found = [u for u, k in UNITS.items() if PERSON_M[0] <= height * k <= PERSON_M[1]]
        if not found:
            raise DataError(f"{scans[0].path.parent}: the scans span {height:.4g} units along {up}; expected a "
                            f"person {PERSON_M[0]}–{PERSON_M[1]} m tall in metres or millimetres (or pass --units, "
                            "--up)")
        units, units_how = found[0], "detected"
    else:
        units_how = "given"
    if units not in UNITS:
        raise DataError(f"--units {units}: expected one of {', '.join(UNITS)}")
    scale = UNITS[units]
    if not PERSON_M[0] <= height * scale <= PERSON_M[1]:
        raise DataError(f"{scans[0].path.parent}: the scans are {height * scale:.3g} m tall in {units} along {up}; "
                        f"expected {PERSON_M[0]}–{PERSON_M[1]} m (check --units and --up)")
    info = {"up": up, "up_from": up_how, "units": units, "units_from": units_how, "scan_height_m": height * scale}
    return R, scale, info


def _pca_normals(points: np.ndarray, k: int = 12) -> np.ndarray:
    """Unit normals of a point cloud: the least-variance direction of each point's k neighbours."""
    _, idx = KDTree(points).query(points, k=k)
    nb = points[idx] - points[idx].mean(1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    return vecs[:, :, 0]


def _orient_outward(points: np.ndarray, normals: np.ndarray, *, per_point: bool) -> np.ndarray:
    """Normals turned away from the vertical axis through the scan's centre: all together when they
    were already consistent (a mesh, a cloud with normals), one by one when they were not (PCA)."""
    c = points.mean(0)
    radial = points - c
    radial[:, 1] = 0.0
    dots = (normals * radial).sum(1)
    if per_point:
        return np.where(dots[:, None] < 0, -normals, normals)
    return -normals if np.median(dots) < 0 else normals


def isolated_points(points: np.ndarray, *, k: int = ISOLATED_K, factor: float = ISOLATED_FACTOR) -> np.ndarray:
    """(N,) bool: points whose mean distance to their ``k`` nearest neighbours exceeds ``factor`` times
    the median of that distance over the scan (stray points of a scanner, far from any surface)."""
    if len(points) <= k:
        return np.zeros(len(points), dtype=bool)
    d, _ = KDTree(points).query(points, k=k + 1)  # the first neighbour is the point itself
    spread = d[:, 1:].mean(1)
    return spread > factor * np.median(spread)


def to_fit_scan(scan: RawScan, R: np.ndarray, scale: float, *, rng: np.random.Generator) -> FitScan:
    """Oriented points of a scan in fite's frame for the fit: area samples of a mesh, or the cloud,
    without its isolated points (:func:`isolated_points`)."""
    v = scale * scan.vertices @ R.T
    if scan.faces is not None:
        s = sample_surface(v, scan.faces, FIT_SAMPLES, rng=rng)
        pts, nrm = s.points, _orient_outward(s.points, s.normals, per_point=False)
    else:
        pick = rng.choice(len(v), min(len(v), FIT_SAMPLES), replace=False)
        pts = v[pick]
        if scan.normals is not None:
            n = scan.normals[pick] @ R.T
            nrm = _orient_outward(pts, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12),
                                  per_point=False)
        else:
            nrm = _orient_outward(pts, _pca_normals(v)[pick], per_point=True)
    keep = ~isolated_points(pts)
    return FitScan(scan.name, np.ascontiguousarray(pts[keep], dtype=np.float64),
                   np.ascontiguousarray(nrm[keep], dtype=np.float64))


def import_raw_scans(
    src: str | os.PathLike,
    space,
    out: str | os.PathLike,
    *,
    fit: BodyFitSettings = DEFAULT_BODY_FIT,
    up: str | None = None,
    units: str | None = None,
    frames: slice | None = None,
    split: SplitSpec = DEFAULT_SPLIT,
    settings: ImportSettings = DEFAULT_SETTINGS,
    body_source: str | None = None,
    progress: bool = False,
) -> tuple[ImportResult, BodyFit]:
    """Fit a body to the raw scans of ``src`` and write the subject folder ``out``.

    Args:
        src: folder of ``.ply``/``.obj`` scans (meshes or point clouds), sorted by name.
        space: the body's :class:`fite.body.shape_space.ShapeSpace`.
        out: the subject folder.
        fit: the fit's settings.
        up, units: ``y|z`` and ``m|mm``, or None to detect them.
        frames, split, settings: as for every importer (``settings.close`` closes open meshes).
        body_source: what the body is (anny, a model file), for subject.json.
        progress: show progress bars.
    """
    files = mesh_files(src)
    files = files[frames] if frames is not None else files
    raws = [read_raw_scan(p) for p in files]
    R, scale, frame_info = detect_frame(raws, up=up, units=units)
    rng = np.random.default_rng(settings.seed)
    scans = [to_fit_scan(r, R, scale, rng=rng) for r in raws]
    result = fit_body(space, scans, fit, progress=progress)
    body = space.body(result.shape)
    by_name = {r.name: (i, r) for i, r in enumerate(raws)}

    def make_frame(f: SourceFrame, rng: np.random.Generator) -> tuple[ScanFrame, dict]:
        i, raw = by_name[f.name]
        v = scale * raw.vertices @ R.T
        if raw.faces is not None:
            v, faces, closed = closed_mesh(v, raw.faces, settings=settings, where=str(raw.path), rng=rng)
        else:
            sc = scans[i]
            v, faces = poisson_points(sc.points, sc.normals, depth=settings.poisson_depth, where=str(raw.path))
            closed = True
        frame = ScanFrame(pose=result.poses[i].numpy(), transl=result.transl[i].numpy(), scan_v=v, scan_f=faces,
                          name=raw.name)
        facts = {"closed_by_poisson": closed, "fit_scan_to_body_mm": round(float(result.scan_to_body_mm[i]), 2),
                 "fit_body_to_scan_mm": round(float(result.body_to_scan_mm[i]), 2),
                 "fit_body_outside_share": round(float(result.outside_share[i]), 4), "fit_start": result.start[i]}
        return frame, facts

    extra = {"body_fit": {"body": body_source, **space.describe(result.shape), **frame_info,
                          "settings": asdict(fit), "final_energy": result.history[-1] if result.history else None,
                          "fit_seconds": round(result.seconds, 1)}}
    source = {"importer": "scans", "folder": str(Path(src).resolve()), "body": body_source, "fitted_body": True,
              "frames_found": len(files)}
    sources = [SourceFrame(name=r.name, path=r.path) for r in raws]
    imported = write_subject(out, body, sources, make_frame, split=split, settings=settings, source=source,
                             extra=extra, progress=progress)
    with owned_folder(out, IMPORT_KIND, legacy_marker=INFO_FILE):
        save_png(Path(out) / SHEET_FILE, fit_contact_sheet(body, result, scans))
    return imported, result


def fit_contact_sheet(body, fit: BodyFit, scans: list[FitScan], *, max_frames: int = 12,
                      size: int = 256) -> np.ndarray:
    """Front and side of evenly spaced frames: the fitted body (blue) inside the translucent scan."""
    from fite.viz import View, contact_sheet, frame_views, render_mesh, render_points

    F = len(scans)
    pick = np.unique(np.linspace(0, F - 1, min(F, max_frames)).round().astype(int))
    with torch.no_grad():
        verts = body.posed_vertices(fit.poses[pick], fit.transl[pick]).numpy()
    faces = body.faces.numpy()
    imgs, labels = [], []
    views = [View.named("front"), View.named("side")]
    for k, i in enumerate(pick):
        sc = scans[i]
        body_pts, scan_pts, scan_nrm = _facing_front(fit.poses[i, 0], verts[k], sc.points, sc.normals)
        framing = frame_views([body_pts, scan_pts], views, size)
        for view in views:
            b = render_mesh(body_pts, faces, view, size=size, framing=framing, colors=(0.35, 0.55, 0.9))
            c = render_points(scan_pts, scan_nrm, view=view, size=size, framing=framing)
            imgs.append((0.5 * b.astype(np.float32) + 0.5 * c.astype(np.float32)).astype(np.uint8))
            labels.append(f"{sc.name} {view.name}: {fit.scan_to_body_mm[i]:.0f} / {fit.body_to_scan_mm[i]:.0f} mm")
    return contact_sheet(imgs, ncols=4, labels=labels,
                         title="fitted body inside the scan; mean distance scan to body / body to scan")


def _facing_front(root_pose: Tensor, body: np.ndarray, points: np.ndarray,
                  normals: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Body, scan points and normals turned about +Y so that the fitted body faces +Z (the front view)."""
    R = axis_angle_to_matrix(root_pose.to(torch.float64)).numpy()
    yaw = np.arctan2(R[0, 2], R[2, 2])  # heading of the body's +Z
    c, s = np.cos(-yaw), np.sin(-yaw)
    turn = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    centre = body.mean(0)
    return (body - centre) @ turn.T, (points - centre) @ turn.T, normals @ turn.T
