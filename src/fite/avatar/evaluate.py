"""Paper-protocol evaluation of a trained run (method §5): per-frame metrics, a table and error renders.

For every subject of a run, the frames of one split (``test``, ``extrapolation`` or ``train``) are
evaluated twice (:func:`fite.avatar.animate.measure_frames`, in ``workers`` processes): the avatar, and the "base" output
(the LBS-posed template, no residuals), which is the paper's reference row. Both point sets and the
ground-truth scan are Poisson-meshed (``poisson_depth``, 9 in the paper protocol) and compared with
bbox-normalised Chamfer d_cham (reported ×10⁵) and normal consistency S_cos.

Ground truth is the whole scan of each frame (``scan_points`` of the training config is not applied).
Frames whose Poisson mesh fails (MeshError) are skipped with a warning and counted.

With ``minimal_body`` a third row measures the naked body (the subject's body mesh posed by LBS),
against the same ground-truth Poisson mesh; the body is already a mesh, so it is not re-meshed.

Files written to ``runs/<name>/report/`` (or ``out_dir``)::

    metrics_<split>.csv   one row per (subject, frame)
    metrics_<split>.md    method rows × subject columns (d_cham ×1e5, S_cos) plus the mean over subjects
    metrics_<split>.json  per-subject means and per-frame values (read by ``fite demo``)
    errors_<split>.png    Fig. 4-like renders: avatar and base coloured by the distance of each point to
                          the nearest scan point (0 → ``ERROR_VMAX_M``), beside the scan
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fite._util.io import atomic_write
from fite.avatar.animate import collect_metrics, frame_jobs, measure_frames, predict, spaced_frames
from fite.avatar.model import AvatarModel, SubjectData
from fite.avatar.train import TrainFrame, load_frames
from fite.data import Subject
from fite.data.subject import SPLITS
from fite.errors import ConfigError, DataError, ShapeError
from fite.geometry.knn import KDTree

log = logging.getLogger(__name__)

__all__ = [
    "ERROR_VMAX_M", "ERROR_CMAP", "METHOD_LABELS", "SubjectMetrics", "EvaluationResult",
    "evaluate_run", "distance_colors", "colorbar_strip", "metrics_table", "spaced_frames",
]

ERROR_VMAX_M = 0.02
"""Distance drawn at the top of the error colour scale, metres (2 cm, as the paper's Fig. 4 range)."""
ERROR_CMAP = "viridis"
"""matplotlib colormap of the error renders (perceptually uniform)."""
ERROR_AMBIENT = 0.6
"""Ambient share of the error renders' shading: enough light that colours stay readable on the scale."""
METHOD_LABELS = {"minimal": "minimal body (naked, LBS-posed)", "base": "base (LBS-posed template)",
                 "fite": "fite (avatar)"}
"""Row labels of the markdown table, in table order ("minimal" only with ``minimal_body``)."""
_KEYS = {"fite": ("chamfer", "cos"), "base": ("chamfer_base", "cos_base"),
         "minimal": ("chamfer_minimal", "cos_minimal")}
_PREFIX = {"fite": "", "base": "base_", "minimal": "minimal_"}  # of the CSV / JSON column names
MAX_POISSON_DEPTH = 16
"""PoissonSettings' largest octree depth."""
_FLOAT_FMT = ".10g"


@dataclass(frozen=True)
class SubjectMetrics:
    """Per-frame paper metrics of one subject on one split.

    Attributes:
        name: subject name.
        folder: the split's folder of this subject.
        frames: names of the evaluated frames (those whose Poisson meshes succeeded), in order.
        chamfer: (T,) float64 avatar Chamfer, unitless (×1e5 gives the paper's unit).
        cos: (T,) float64 avatar normal consistency S_cos.
        chamfer_base: (T,) float64 Chamfer of the LBS-posed template.
        cos_base: (T,) float64 S_cos of the LBS-posed template.
        skipped: frames selected but not evaluated (MeshError).
        chamfer_minimal: (T,) float64 Chamfer of the naked LBS-posed body, or None when not measured.
        cos_minimal: (T,) float64 its S_cos, or None.
    """

    name: str
    folder: str
    frames: tuple[str, ...]
    chamfer: np.ndarray
    cos: np.ndarray
    chamfer_base: np.ndarray
    cos_base: np.ndarray
    skipped: int
    chamfer_minimal: np.ndarray | None = None
    cos_minimal: np.ndarray | None = None

    @property
    def methods(self) -> tuple[str, ...]:
        """Measured methods, in table order ("minimal" first when present, then "base", "fite")."""
        return tuple(m for m in METHOD_LABELS if getattr(self, _KEYS[m][0]) is not None)

    def mean(self, key: str) -> float:
        """Mean of the field ``key`` (e.g. "chamfer", "cos_base"); NaN when empty or not measured."""
        v = getattr(self, key)
        return float(np.mean(v)) if v is not None and len(v) else float("nan")


@dataclass(frozen=True)
class EvaluationResult:
    """What :func:`evaluate_run` measured and wrote.

    Attributes:
        split: the evaluated split.
        subjects: one SubjectMetrics per subject of the run, in the run's order.
        table: the markdown table (also in ``paths["md"]``).
        paths: written files by kind: "csv", "md", "json", "png".
        skipped: frames skipped over all subjects (MeshError).
    """

    split: str
    subjects: tuple[SubjectMetrics, ...]
    table: str
    paths: dict[str, Path]
    skipped: int


# ----------------------------------------------------------------------------------- colours
def _colormap(cmap: str):
    from fite._util.deps import require

    matplotlib = require("matplotlib", feature="error colours")
    try:
        return matplotlib.colormaps[cmap]
    except KeyError:
        raise ConfigError(f"colormap {cmap!r} is unknown to matplotlib; expected e.g. 'viridis'") from None


def distance_colors(points: np.ndarray, ref: np.ndarray, *, vmax: float = ERROR_VMAX_M,
                    cmap: str = ERROR_CMAP) -> tuple[np.ndarray, np.ndarray]:
    """Colour each point by its distance to the nearest reference point (KD-tree), on a fixed scale.

    Args:
        points: (N, 3) float points to colour, metres.
        ref: (M, 3) float reference points (the ground-truth scan), metres.
        vmax: distance drawn at the top of the colormap; larger distances are clipped to it.
        cmap: matplotlib colormap name; 0 m is its bottom.

    Returns:
        colors: (N, 3) float64 RGB in [0, 1]. dist: (N,) float64 distances, metres.
    """
    p, r = np.asarray(points, dtype=np.float64), np.asarray(ref, dtype=np.float64)
    for name, a in (("points", p), ("ref", r)):
        if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
            raise ShapeError(f"field {name!r} has shape {a.shape}; expected (N ≥ 1, 3) float")
    if not (np.isfinite(vmax) and vmax > 0):
        raise ConfigError(f"error colour scale vmax is {vmax}; expected a positive distance")
    dist, _ = KDTree(r).query(p)
    colors = _colormap(cmap)(np.clip(dist / vmax, 0.0, 1.0))[:, :3].astype(np.float64)
    return colors, dist


def colorbar_strip(width: int, *, height: int = 14, cmap: str = ERROR_CMAP) -> np.ndarray:
    """(height, width, 3) uint8 horizontal gradient of ``cmap``, bottom of the scale on the left."""
    row = _colormap(cmap)(np.linspace(0.0, 1.0, width))[:, :3]
    return np.repeat(np.rint(row * 255).astype(np.uint8)[None], height, axis=0)


# ----------------------------------------------------------------------------------- tables and files
def _fmt(x: float, digits: int) -> str:
    return "n/a" if not np.isfinite(x) else f"{x:.{digits}f}"


def metrics_table(subjects: Sequence[SubjectMetrics], *, split: str = "test") -> str:
    """Markdown table in the paper's layout: method rows, per subject d_cham ×1e5 and S_cos, and a mean.

    The mean column is the mean over subjects of the per-subject means (each subject counts once).
    """
    head = ["method"]
    for s in subjects:
        head += [f"{s.name} d_cham ×1e5 ↓", f"{s.name} S_cos ↑"]
    head += ["mean d_cham ×1e5 ↓", "mean S_cos ↑"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":---"] + ["---:"] * (len(head) - 1)) + "|"]
    methods = [m for m in METHOD_LABELS if all(m in s.methods for s in subjects)]
    for method in methods:
        kc, ks = _KEYS[method]
        cham = [s.mean(kc) * 1e5 for s in subjects]
        cos = [s.mean(ks) for s in subjects]
        cells = [METHOD_LABELS[method]]
        for c, k in zip(cham, cos, strict=True):
            cells += [_fmt(c, 3), _fmt(k, 4)]
        cells += [_fmt(float(np.mean(cham)), 3), _fmt(float(np.mean(cos)), 4)]
        lines.append("| " + " | ".join(cells) + " |")
    if "base" in methods and "fite" in methods:
        ratios = [s.mean("chamfer") / s.mean("chamfer_base") for s in subjects]
        cells = ["avatar / base (d_cham ratio; S_cos difference)"]
        for s, q in zip(subjects, ratios, strict=True):
            cells += [f"{_fmt(q, 2)}×", f"{s.mean('cos') - s.mean('cos_base'):+.4f}"]
        cells += [f"{_fmt(float(np.mean(ratios)), 2)}×", ""]
        lines.append("| " + " | ".join(cells) + " |")
    counts = ", ".join(f"{s.name} {len(s.frames)}" + (f" (+{s.skipped} skipped)" if s.skipped else "")
                       for s in subjects)
    caption = (f"Paper protocol (method §5) on the {split} split: Poisson meshes, bbox-normalised Chamfer "
               f"d_cham ×10⁵ (lower is better) and normal consistency S_cos (higher is better); the mean "
               f"is over subjects. Frames: {counts}.")
    return "\n".join(lines) + "\n\n" + caption + "\n" + worse_than_base(subjects)


def worse_than_base(subjects: Sequence[SubjectMetrics]) -> str:
    """Markdown list of every frame whose avatar Chamfer exceeds its base's ("" when there is none)."""
    items = [f"- {s.name} {name}: avatar {1e5 * a:.3f} vs base {1e5 * b:.3f} ({a / b:.2f}×)"
             for s in subjects for name, a, b in zip(s.frames, s.chamfer, s.chamfer_base, strict=True)
             if a > b]
    if not items:
        return ""
    n = sum(len(s.frames) for s in subjects)
    return f"\nFrames where the avatar is worse than its base ({len(items)} of {n}):\n\n" + "\n".join(items) + "\n"


def _columns(methods: Sequence[str]) -> list[tuple[str, str, float]]:
    """(column name, SubjectMetrics field, scale) of the measured methods, avatar first."""
    cols = []
    for m in ("fite", "base", "minimal"):
        if m in methods:
            kc, ks = _KEYS[m]
            cols += [(f"{_PREFIX[m]}chamfer_x1e5", kc, 1e5), (f"{_PREFIX[m]}cos_sim", ks, 1.0)]
    return cols


def _write_csv(path: Path, subjects: Sequence[SubjectMetrics]) -> None:
    cols = _columns(subjects[0].methods)
    with atomic_write(path, "w") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["subject", "frame"] + [c for c, _, _ in cols])
        for s in subjects:
            for t, name in enumerate(s.frames):
                w.writerow([s.name, name] + [format(float(getattr(s, k)[t] * k_scale), _FLOAT_FMT)
                                             for _, k, k_scale in cols])


def _json_float(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _write_json(path: Path, subjects: Sequence[SubjectMetrics], settings: dict) -> None:
    """Per subject: ``mean_<column>`` (None when no frame was evaluated) and the per-frame ``<column>``."""
    blob: dict = {"settings": settings, "subjects": {}}
    for s in subjects:
        cols = _columns(s.methods)
        entry = {"folder": s.folder, "num_frames": len(s.frames), "skipped": s.skipped}
        entry.update({f"mean_{c}": _json_float(s.mean(k) * scale) for c, k, scale in cols})
        entry["frames"] = list(s.frames)
        entry.update({c: (getattr(s, k) * scale).tolist() for c, k, scale in cols})
        blob["subjects"][s.name] = entry
    with atomic_write(path, "w") as f:
        json.dump(blob, f, indent=2)
        f.write("\n")


# ----------------------------------------------------------------------------------- error renders
def _splat_radius(points: np.ndarray, pixels_per_metre: float, size: int) -> float:
    """Splat radius (pixels) at which neighbouring points touch: 0.6 × median neighbour spacing,
    between the renderer's default (1.5 px per 512) and 1/40 of the picture."""
    d, _ = KDTree(points).query(points, k=2)
    spacing_px = float(np.median(d[:, 1])) * pixels_per_metre
    lo = max(1.0, 1.5 * size / 512)
    return float(np.clip(0.6 * spacing_px, lo, max(lo, size / 40)))


def _error_row(model: AvatarModel, g: torch.Tensor, sd: SubjectData, fr: TrainFrame, views: list,
               size: int, vmax: float, cmap: str) -> tuple[list[np.ndarray], list[str]]:
    """Renders [avatar, base, scan] per view of one frame, one framing for the row."""
    from fite.viz import frame_views, render_points

    pose, transl = fr.pose[None], fr.transl[None]
    pr = predict(model, g, sd, pose, transl)
    pb = predict(model, g, sd, pose, transl, base=True)
    gt = (fr.points + fr.transl).numpy()
    clouds = [(pr.x[0].numpy(), pr.n[0].numpy()), (pb.x[0].numpy(), pb.n[0].numpy())]
    cols, dists = zip(*(distance_colors(x, gt, vmax=vmax, cmap=cmap) for x, _ in clouds), strict=True)
    framing = frame_views([c[0] for c in clouds] + [gt], views, size)
    radii = [_splat_radius(x, framing.pixels_per_metre, size) for x in (clouds[0][0], clouds[1][0], gt)]
    imgs, labels = [], []
    for view in views:
        for (x, n), c, r in zip(clouds, cols, radii[:2], strict=True):
            imgs.append(render_points(x, n, colors=c, view=view, size=size, framing=framing, radius=r,
                                      ambient=ERROR_AMBIENT))
        imgs.append(render_points(gt, fr.normals.numpy(), view=view, size=size, framing=framing,
                                  radius=radii[2]))
        labels += [f"{sd.name} {fr.name} fite {1e3 * dists[0].mean():.1f} mm",
                   f"base {1e3 * dists[1].mean():.1f} mm", f"scan ({view.name})"]
    return imgs, labels


def _error_sheet(rows: list[tuple[list[np.ndarray], list[str]]], ncols: int, split: str, vmax: float,
                 cmap: str) -> np.ndarray:
    from fite.viz import contact_sheet

    imgs = [im for r in rows for im in r[0]]
    labels = [lb for r in rows for lb in r[1]]
    title = (f"{split}: distance of each point to the nearest scan point, 0 to {100 * vmax:g} cm "
             f"({cmap}); labels give the mean")
    sheet = contact_sheet(imgs, ncols=ncols, labels=labels, title=title)
    pad = 4  # contact_sheet's default padding
    bar = contact_sheet([colorbar_strip(sheet.shape[1] - 2 * pad, cmap=cmap)], ncols=1,
                        labels=[f"colour scale ({cmap}): 0 cm (left) to {100 * vmax:g} cm and more (right)"])
    return np.concatenate([sheet, bar], axis=0)


# ----------------------------------------------------------------------------------- entry
def evaluate_run(run_dir: str | Path, *, split: str = "test", max_frames: int | None = None,
                 poisson_depth: int = 9, num_samples: int = 200_000, out_dir: str | Path | None = None,
                 seed: int = 0, render_frames: int = 1, views: Sequence[str] = ("front",),
                 render_size: int = 256, error_vmax: float = ERROR_VMAX_M, cmap: str = ERROR_CMAP,
                 minimal_body: bool = False, progress: bool = True,
                 overrides: Sequence[str] | None = None, workers: int = 1) -> EvaluationResult:
    """Evaluate every subject of a trained run on one split (paper protocol) and write the report.

    Args:
        run_dir: ``runs/<name>`` with config.yaml and a checkpoint.
        split: one of ``fite.data.subject.SPLITS``.
        max_frames: evaluate at most this many frames per subject, evenly spaced; None for all.
        poisson_depth: octree depth of the Poisson meshes (9 = the paper-protocol meshes).
        num_samples: surface samples per mesh for the metrics (200000 in the paper).
        out_dir: report folder (default ``run_dir/report``).
        seed: seed of the surface sampling.
        render_frames: frames per subject in the error renders (the middle evaluated ones).
        views: view names of the error renders ("front", "side", ...).
        render_size: pixels per rendered picture (square).
        error_vmax: distance at the top of the error colour scale, metres.
        cmap: matplotlib colormap of the error renders.
        minimal_body: also measure the naked body posed by LBS (a third table row).
        progress: show a tqdm bar over the frames.
        overrides: ``key=value`` settings applied to the run's config before loading (inference
            settings such as ``novelty_gate=false``).
        workers: processes that mesh and measure frames side by side (the numbers do not depend on it).

    Returns:
        EvaluationResult with the metrics, the table and the written paths.

    Raises:
        ConfigError: for an unknown split or out-of-range settings.
        DataError: when the run cannot be loaded or a subject has no frames in the split.
    """
    from tqdm import tqdm

    from fite.avatar.run import load_run
    from fite.geometry.poisson import PoissonSettings
    from fite.viz import parse_views, save_png

    if split not in SPLITS:
        raise ConfigError(f"split {split!r} is unknown; expected one of {', '.join(SPLITS)}")
    if max_frames is not None and max_frames < 1:
        raise ConfigError(f"max_frames is {max_frames}; expected at least 1 (or None for all)")
    if num_samples < 1:
        raise ConfigError(f"num_samples is {num_samples}; expected at least 1")
    if not 1 <= poisson_depth <= MAX_POISSON_DEPTH:
        raise ConfigError(f"poisson_depth is {poisson_depth}; expected 1..{MAX_POISSON_DEPTH} (paper: 9)")
    if workers < 1:
        raise ConfigError(f"workers is {workers}; expected at least 1")
    if render_frames < 1 or render_size < 16:
        raise ConfigError(f"render_frames {render_frames} / render_size {render_size}: expected ≥ 1 / ≥ 16")
    view_list = parse_views(",".join(views))
    run_dir = Path(run_dir)
    out = Path(out_dir) if out_dir is not None else run_dir / "report"
    cfg, extra, model, feats, datas = load_run(run_dir, overrides=list(overrides or ()))
    gt_cfg = dataclasses.replace(cfg, scan_points=0)  # the whole scan is the ground truth
    subjects = [Subject(p) for p in extra["subjects"]]
    for s in subjects:  # fail before any slow work
        if not s.frame_paths(split):
            raise DataError(f"{s.root / split}: no {split} frames of subject {s.name}; "
                            f"cannot evaluate split {split!r}")
    selected = [spaced_frames(load_frames(s, i, gt_cfg, split=split), max_frames)
                for i, s in enumerate(subjects)]
    poisson = PoissonSettings(depth=poisson_depth, full_depth=min(PoissonSettings.full_depth, poisson_depth))
    keys = ("chamfer", "cos", "chamfer_base", "cos_base")
    jobs = [frame_jobs(model, feats[i], sd, frames, minimal_body=minimal_body)
            for i, (sd, frames) in enumerate(zip(datas, selected, strict=True))]
    bar = tqdm(total=sum(map(len, selected)), disable=not progress, desc="fite evaluate", unit="frame")
    flat = measure_frames([j for js in jobs for j in js], workers=workers, on_result=lambda: bar.update(1),
                          num_samples=num_samples, seed=seed, poisson=poisson)
    bar.close()
    results, rows, at = [], [], 0
    for i, (s, sd, frames) in enumerate(zip(subjects, datas, selected, strict=True)):
        acc = collect_metrics(flat[at:at + len(frames)], minimal_body=minimal_body)  # failed frames: logged
        at += len(frames)
        arrays = {k: np.asarray(acc[k], dtype=np.float64) for k in keys}
        if minimal_body:
            arrays.update({k: np.asarray(acc[k], dtype=np.float64) for k in ("chamfer_minimal", "cos_minimal")})
        results.append(SubjectMetrics(name=s.name, folder=str(s.root / split), frames=tuple(acc["frames"]),
                                      skipped=len(frames) - len(acc["frames"]), **arrays))
        done = set(acc["frames"])
        shown = [fr for fr in frames if fr.name in done] or frames  # prefer frames that were measured
        for fr in spaced_frames(shown, render_frames) if render_frames > 1 else [shown[len(shown) // 2]]:
            rows.append(_error_row(model, feats[i], sd, fr, view_list, render_size, error_vmax, cmap))
    skipped = sum(r.skipped for r in results)
    if skipped:
        log.warning("%d frame(s) of split %s not evaluated (Poisson mesh failed)", skipped, split)
    table = metrics_table(results, split=split)
    paths = {k: out / f"{stem}_{split}.{k}" for k, stem in
             (("csv", "metrics"), ("md", "metrics"), ("json", "metrics"), ("png", "errors"))}
    _write_csv(paths["csv"], results)
    with atomic_write(paths["md"], "w") as f:
        f.write(table)
    settings = {"run": str(run_dir.resolve()), "split": split, "max_frames": max_frames,
                "poisson_depth": poisson_depth, "num_samples": num_samples, "seed": seed,
                "minimal_body": minimal_body, "ground_truth": "whole scan", "error_vmax_m": error_vmax,
                "cmap": cmap, "novelty_gate": cfg.novelty_gate, "overrides": list(overrides or ())}
    _write_json(paths["json"], results, settings)
    save_png(paths["png"], _error_sheet(rows, 3 * len(view_list), split, error_vmax, cmap))
    return EvaluationResult(split, tuple(results), table, paths, skipped)
