"""Evaluation metrics: the paper's mesh protocol (method §5) and POP's raw point metrics (§4.6, §7.2).

``paper_metrics`` reproduces ``measure_error.py``: bbox-normalised point-to-surface Chamfer and Hausdorff
distances from 200k area-uniform face samples each way, and the normal consistency of nearest samples. It
runs either through pymeshlab's Hausdorff filter, as the published script does, or through fite's own
sampler plus libigl's exact point-to-triangle distances; the tests check that the two agree.
``paper_metrics_points`` Poisson-meshes two point clouds first. ``point_metrics`` gives POP's s2m/m2s and
normal errors on raw points, and ``fast_chamfer`` a cheap bbox-normalised Chamfer for training-time
monitoring. Nearest neighbours always come from a KD-tree; no N×M matrix is built.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np

from fite._util.checks import check_finite, check_shape
from fite._util.deps import require
from fite.errors import ConfigError, MeshError, ShapeError
from fite.geometry.knn import nearest
from fite.geometry.sampling import sample_surface

log = logging.getLogger(__name__)

MAX_DIST_FRAC = 0.5
"""MeshLab's Hausdorff ``MaxDist`` default: 50% of the *current* mesh's bbox diagonal (method §5)."""


@dataclass(frozen=True)
class PaperMetrics:
    """Mesh-to-mesh errors with the normalisations of ``measure_error.py`` (method §5).

    Attributes:
        chamfer: ½(mean (d_gt→pred / diag_gt)² + mean (d_pred→gt / diag_pred)²), unitless.
        hausdorff: max over both directions of the normalised distances.
        cos_sim: ½(|mean n_gt·n_nn| + |mean n_pred·n_nn|), nearest samples point to point.
        chamfer_gt_to_pred: mean (d_gt→pred / diag_gt)², samples on the GT.
        chamfer_pred_to_gt: mean (d_pred→gt / diag_pred)², samples on the prediction.
        mean_gt_to_pred: mean d_gt→pred / diag_gt.
        mean_pred_to_gt: mean d_pred→gt / diag_pred.
        cos_gt_to_pred: signed mean n_gt·n_nn over GT samples (c₁).
        cos_pred_to_gt: signed mean n_pred·n_nn over predicted samples (c₂).
        diag_gt: bbox diagonal of the GT vertices, in the mesh's units.
        diag_pred: bbox diagonal of the predicted vertices.
        num_samples_gt: GT samples kept for the distances (those within MaxDist).
        num_samples_pred: predicted samples kept for the distances.
        method: "pymeshlab" or "kdtree".
    """

    chamfer: float
    hausdorff: float
    cos_sim: float
    chamfer_gt_to_pred: float
    chamfer_pred_to_gt: float
    mean_gt_to_pred: float
    mean_pred_to_gt: float
    cos_gt_to_pred: float
    cos_pred_to_gt: float
    diag_gt: float
    diag_pred: float
    num_samples_gt: int
    num_samples_pred: int
    method: str

    @property
    def chamfer_x1e5(self) -> float:
        """Chamfer ×10⁵, the unit of the paper's tables."""
        return self.chamfer * 1e5


@dataclass(frozen=True)
class PointMetrics:
    """POP's raw point-set errors (method §4.6, §7.2), in the points' units (metres).

    Attributes:
        s2m: mean over GT points of the squared distance to the nearest predicted point, m².
        m2s: mean over predicted points of the squared distance to the nearest GT point, m².
        m2s_plane: point-to-plane m2s, mean ((q − x)·n_q)² with q the nearest GT point (the training
            loss's form), m².
        normal_l1: mean over (N, 3) of |n_pred − n_q|, q the GT point nearest each predicted point.
        num_pred: number of predicted points.
        num_gt: number of GT points.
    """

    s2m: float
    m2s: float
    m2s_plane: float
    normal_l1: float
    num_pred: int
    num_gt: int

    s2m_x1e4 = property(lambda self: self.s2m * 1e4, doc="s2m in 10⁻⁴ m², as POP reports it.")
    m2s_x1e4 = property(lambda self: self.m2s * 1e4, doc="m2s in 10⁻⁴ m².")

    @property
    def chamfer_x1e4(self) -> float:
        """POP's Chamfer, s2m + m2s, in 10⁻⁴ m²."""
        return (self.s2m + self.m2s) * 1e4


def _to_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _points(name: str, x, *, spec: str = "N 3", dims: dict[str, int] | None = None) -> np.ndarray:
    """Validated (N, 3) float64 copy of an array or tensor; N ≥ 1 and finite."""
    x = _to_numpy(x)
    check_shape(name, x, spec, dims=dims)
    if not np.issubdtype(x.dtype, np.number) or np.iscomplexobj(x):
        raise ShapeError(f"field {name!r} has dtype {x.dtype}; expected float")
    if len(x) == 0:
        raise ShapeError(f"field {name!r} has shape {x.shape}; expected at least one point")
    x = x.astype(np.float64)
    check_finite(name, x)
    return x


def _mesh(name: str, v, f) -> tuple[np.ndarray, np.ndarray]:
    """Validated float64 vertices and int64 faces that index them."""
    v = _points(f"{name}_v", v, spec="V 3")
    f = _to_numpy(f)
    check_shape(f"{name}_f", f, "F 3", kind="int")
    if len(f) == 0:
        raise MeshError(f"mesh {name!r} has no faces; expected a triangle mesh")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise MeshError(
            f"field {name + '_f'!r} indexes vertices {f.min()}..{f.max()}; mesh has {len(v)} vertices"
        )
    return v, f


def _bbox_diag(x: np.ndarray) -> float:
    return float(np.linalg.norm(x.max(0) - x.min(0)))


def _cos_terms(
    p_a: np.ndarray, n_a: np.ndarray, p_b: np.ndarray, n_b: np.ndarray
) -> tuple[float, float]:
    """Signed means c₁, c₂ of n·n' between each sample and its nearest sample on the other mesh."""
    _, idx_ab = nearest(p_a, p_b)
    _, idx_ba = nearest(p_b, p_a)
    c1 = float(np.einsum("ij,ij->i", n_a, n_b[idx_ab]).mean())
    c2 = float(np.einsum("ij,ij->i", n_b, n_a[idx_ba]).mean())
    return c1, c2


def _distances_kdtree(gt, pred, num_samples, rng, max_dist):
    """Exact point-to-triangle distances of fite's area-uniform samples (libigl AABB tree)."""
    igl = require("igl", feature="paper metrics (method 'kdtree')")
    s_gt = sample_surface(*gt, num_samples, rng=rng)
    s_pred = sample_surface(*pred, num_samples, rng=rng)
    d_ab = np.sqrt(igl.point_mesh_squared_distance(s_gt.points, *pred)[0])
    d_ba = np.sqrt(igl.point_mesh_squared_distance(s_pred.points, *gt)[0])
    if max_dist is not None:  # MeshLab drops samples with no target point within MaxDist
        d_ab, d_ba = d_ab[d_ab <= max_dist], d_ba[d_ba <= max_dist]
    return d_ab, d_ba, s_gt, s_pred


def _hausdorff_layer(ms, pymeshlab, sampled: int, target: int, num_samples: int, max_dist):
    """One pymeshlab Hausdorff call; per-sample distances (K,) float64 from the sample layer."""
    before = ms.mesh_number()
    ms.get_hausdorff_distance(
        sampledmesh=sampled,
        targetmesh=target,
        savesample=True,
        sampleface=True,
        samplevert=False,
        sampleedge=False,
        samplefauxedge=False,
        samplenum=num_samples,
        maxdist=pymeshlab.PureValue(max_dist),
    )
    layers = [ms.mesh(i) for i in range(before, ms.mesh_number())]
    samples = [m for m in layers if m.label() == "Hausdorff Sample Point"] or layers[-1:]
    # The quality ("scalar") of each sample vertex is its distance to the target (method §5).
    return samples[0].vertex_scalar_array().astype(np.float64)


def _distances_pymeshlab(gt, pred, num_samples, max_dist):
    pymeshlab = require("pymeshlab", feature="paper metrics (method 'pymeshlab')")
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=gt[0], face_matrix=gt[1]), "gt")
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=pred[0], face_matrix=pred[1]), "pred")
    if max_dist is None:  # no sample is farther than the diagonal of the union bbox
        max_dist = 1.01 * _bbox_diag(np.concatenate([gt[0], pred[0]]))
    d_ab = _hausdorff_layer(ms, pymeshlab, 0, 1, num_samples, max_dist)
    d_ba = _hausdorff_layer(ms, pymeshlab, 1, 0, num_samples, max_dist)
    return d_ab, d_ba


def paper_metrics(
    gt_v,
    gt_f,
    pred_v,
    pred_f,
    *,
    num_samples: int = 200_000,
    rng: np.random.Generator | int | None = 0,
    method: Literal["pymeshlab", "kdtree"] = "kdtree",
    max_dist_frac: float | None = MAX_DIST_FRAC,
) -> PaperMetrics:
    """Chamfer, Hausdorff and normal consistency of two meshes, as ``measure_error.py`` (method §5).

    Distances: ``num_samples`` area-uniform samples on the faces of each mesh, exact distance to the
    other mesh's surface, divided by the bbox diagonal of the *sampled* mesh (d_gt→pred / diag_gt,
    d_pred→gt / diag_pred). Chamfer = ½(mean d²_gt→pred + mean d²_pred→gt) of the normalised distances;
    Hausdorff = their max. Normals: the face normals of fresh area-uniform samples, each matched to the
    nearest sample of the other mesh (KD-tree, point to point); cos_sim = ½(|c₁| + |c₂|), the absolute
    value of the *means*.

    ``method="pymeshlab"`` runs MeshLab's Hausdorff filter as the published script does (its own random
    samples, float32 distances). ``"kdtree"`` (default; faster, seeded, agrees within Monte-Carlo noise)
    samples with ``fite.geometry.sampling.sample_surface`` and measures with libigl's AABB tree; its samples also
    serve for the normals. Either way the normal samples are drawn from ``rng``.

    Args:
        gt_v: (V, 3) float GT vertices.
        gt_f: (F, 3) int GT faces.
        pred_v: (V', 3) float reconstructed vertices.
        pred_f: (F', 3) int reconstructed faces.
        num_samples: samples per mesh (200000 in the paper).
        rng: Generator or seed for fite's sampling.
        method: "kdtree" or "pymeshlab".
        max_dist_frac: samples farther than this fraction of the *prediction's* bbox diagonal from the
            other mesh are dropped, as MeshLab's MaxDist default (50% of the current mesh, which is the
            recon, loaded last in the published script) does; None keeps every sample.

    Returns:
        PaperMetrics, unitless except the diagonals.

    Raises:
        ShapeError, NonFiniteError, MeshError: for invalid meshes; ConfigError for an unknown method.
        MissingDependencyError: when libigl or pymeshlab is missing.
    """
    if method not in ("pymeshlab", "kdtree"):
        raise ConfigError(f"paper_metrics: method is {method!r}; expected 'pymeshlab' or 'kdtree'")
    if num_samples < 1:
        raise ConfigError(f"paper_metrics: num_samples is {num_samples}; expected at least 1")
    gt, pred = _mesh("gt", gt_v, gt_f), _mesh("pred", pred_v, pred_f)
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    diag_gt, diag_pred = _bbox_diag(gt[0]), _bbox_diag(pred[0])
    if not (diag_gt > 0 and diag_pred > 0):
        raise MeshError(f"a mesh has a zero bbox diagonal (gt {diag_gt}, pred {diag_pred})")
    max_dist = None if max_dist_frac is None else max_dist_frac * diag_pred
    if method == "kdtree":
        # Deviation (method §5): the distance samples also serve for the normals, where the published
        # script draws a second, independent set with trimesh; both are area-uniform.
        d_ab, d_ba, s_gt, s_pred = _distances_kdtree(gt, pred, num_samples, rng, max_dist)
    else:
        d_ab, d_ba = _distances_pymeshlab(gt, pred, num_samples, max_dist)
        s_gt = sample_surface(*gt, num_samples, rng=rng)
        s_pred = sample_surface(*pred, num_samples, rng=rng)
    if len(d_ab) == 0 or len(d_ba) == 0:
        raise MeshError(
            f"no sample lies within MaxDist {max_dist:.4g} of the other mesh "
            f"(kept {len(d_ab)} gt, {len(d_ba)} pred); the meshes do not overlap"
        )
    if min(len(d_ab), len(d_ba)) < num_samples:
        log.warning(
            "MaxDist dropped samples: kept %d/%d on gt and %d/%d on pred",
            *(len(d_ab), num_samples, len(d_ba), num_samples),
        )
    n_ab, n_ba = d_ab / diag_gt, d_ba / diag_pred
    c1, c2 = _cos_terms(s_gt.points, s_gt.normals, s_pred.points, s_pred.normals)
    cham_ab, cham_ba = float(np.mean(n_ab**2)), float(np.mean(n_ba**2))
    return PaperMetrics(
        chamfer=0.5 * (cham_ab + cham_ba),
        hausdorff=float(max(n_ab.max(), n_ba.max())),
        cos_sim=0.5 * (abs(c1) + abs(c2)),
        chamfer_gt_to_pred=cham_ab,
        chamfer_pred_to_gt=cham_ba,
        mean_gt_to_pred=float(n_ab.mean()),
        mean_pred_to_gt=float(n_ba.mean()),
        cos_gt_to_pred=c1,
        cos_pred_to_gt=c2,
        diag_gt=diag_gt,
        diag_pred=diag_pred,
        num_samples_gt=len(d_ab),
        num_samples_pred=len(d_ba),
        method=method,
    )


def paper_metrics_points(
    gt_points,
    gt_normals,
    pred_points,
    pred_normals,
    *,
    poisson=None,
    num_samples: int = 200_000,
    rng: np.random.Generator | int | None = 0,
    method: Literal["pymeshlab", "kdtree"] = "kdtree",
    max_dist_frac: float | None = MAX_DIST_FRAC,
) -> PaperMetrics:
    """Poisson-mesh a GT and a predicted oriented point cloud, then ``paper_metrics`` (method §5).

    The published script compares ``*_poisson.ply`` meshes whose settings are not published; ``poisson``
    (a ``fite.geometry.poisson.PoissonSettings``) defaults to that module's default. A mesh that does not
    close is retried with a larger reconstruction cube (``closed_poisson_mesh``).

    Args:
        gt_points: (N, 3) float GT points.
        gt_normals: (N, 3) float GT unit normals.
        pred_points: (M, 3) float predicted points.
        pred_normals: (M, 3) float predicted unit normals.
        poisson: PoissonSettings, or None for the default.
        num_samples, rng, method, max_dist_frac: as ``paper_metrics``.

    Returns:
        PaperMetrics of the two Poisson meshes.
    """
    from fite.geometry.poisson import (  # written alongside this module
        PoissonSettings,
        closed_poisson_mesh,
    )

    meshes = []
    for name, p, n in (("gt", gt_points, gt_normals), ("pred", pred_points, pred_normals)):
        dims: dict[str, int] = {}
        p = _points(f"{name}_points", p, dims=dims)
        n = _points(f"{name}_normals", n, dims=dims)
        meshes.append(closed_poisson_mesh(p, n, poisson or PoissonSettings()))
    return paper_metrics(
        *meshes[0],
        *meshes[1],
        num_samples=num_samples,
        rng=rng,
        method=method,
        max_dist_frac=max_dist_frac,
    )


def point_metrics(pred_points, pred_normals, gt_points, gt_normals) -> PointMetrics:
    """POP's point-set errors between a predicted and a GT oriented point cloud (method §4.6, §7.2).

    Args:
        pred_points: (M, 3) float predicted points, metres (array or tensor).
        pred_normals: (M, 3) float predicted unit normals.
        gt_points: (N, 3) float GT points.
        gt_normals: (N, 3) float GT unit normals.

    Returns:
        PointMetrics (squared distances in m²; see its ``*_x1e4`` properties).

    Raises:
        ShapeError: naming the argument whose shape is wrong; NonFiniteError for NaN or Inf.
    """
    dp: dict[str, int] = {}
    dg: dict[str, int] = {}
    pred_p = _points("pred_points", pred_points, dims=dp)
    pred_n = _points("pred_normals", pred_normals, dims=dp)
    gt_p = _points("gt_points", gt_points, dims=dg)
    gt_n = _points("gt_normals", gt_normals, dims=dg)
    d_gt, _ = nearest(gt_p, pred_p)  # (N,)
    d_pred, idx = nearest(pred_p, gt_p)  # (M,)
    plane = np.einsum("ij,ij->i", gt_p[idx] - pred_p, gt_n[idx])
    return PointMetrics(
        s2m=float(np.mean(d_gt**2)),
        m2s=float(np.mean(d_pred**2)),
        m2s_plane=float(np.mean(plane**2)),
        normal_l1=float(np.abs(pred_n - gt_n[idx]).mean()),
        num_pred=len(pred_p),
        num_gt=len(gt_p),
    )


def fast_chamfer(
    pred_points,
    gt_points,
    *,
    normalise_by: Literal["gt_bbox", "each_bbox", "none"] = "gt_bbox",
) -> float:
    """Bbox-normalised point-to-point Chamfer, ½(mean d²_gt→pred + mean d²_pred→gt).

    An approximation of the paper protocol (method §5) for training-time monitoring: it uses the given
    points instead of Poisson meshes and face samples, and nearest *points* instead of the nearest surface,
    so it is biased upwards by the point spacing. Normalisation: "gt_bbox" divides both terms by the GT
    bbox diagonal; "each_bbox" divides each by its own source's diagonal, as the paper does; "none"
    returns squared distances in the points' units.

    Args:
        pred_points: (M, 3) float predicted points (array or tensor).
        gt_points: (N, 3) float GT points.
        normalise_by: "gt_bbox", "each_bbox" or "none".

    Returns:
        The Chamfer value as a float.
    """
    if normalise_by not in ("gt_bbox", "each_bbox", "none"):
        raise ConfigError(
            f"fast_chamfer: normalise_by is {normalise_by!r}; expected 'gt_bbox', 'each_bbox' or 'none'"
        )
    pred = _points("pred_points", pred_points)
    gt = _points("gt_points", gt_points)
    d_gt, _ = nearest(gt, pred)
    d_pred, _ = nearest(pred, gt)
    s_gt = s_pred = 1.0
    if normalise_by == "gt_bbox":
        s_gt = s_pred = _bbox_diag(gt)
    elif normalise_by == "each_bbox":
        s_gt, s_pred = _bbox_diag(gt), _bbox_diag(pred)
    if not (s_gt > 0 and s_pred > 0):
        raise MeshError("fast_chamfer: a point set has a zero bbox diagonal; cannot normalise")
    return 0.5 * (float(np.mean((d_gt / s_gt) ** 2)) + float(np.mean((d_pred / s_pred) ** 2)))
