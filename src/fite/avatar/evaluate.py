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

:func:`evaluate_runs` measures several runs of the same subjects in one table: the frames are picked
once (from the first run's subject folders), each frame's ground-truth Poisson mesh, base output
(from the first run whose ``method`` is not "pop") and naked body are built once and shared, and every
run's avatar is a row of its own, labelled by its method and run folder (``fite (runs/demo)``). A POP
run's base is the posed body sampled at its points, so a fite run's template is preferred as the base.
Ratio rows give each run against the base and each later run against the first; a frame whose mesh
fails for any row is left out of every row, so all rows measure the same frames. The CSV and JSON
columns are ``<key>_chamfer_x1e5``/``<key>_cos_sim`` per run (the key is its method, e.g. ``pop``, or
method and folder where methods repeat), then ``base_*`` and ``minimal_*``.

Files written to ``runs/<name>/report/`` (or ``out_dir``)::

    metrics_<split>.csv   one row per (subject, frame)
    metrics_<split>.md    method rows × subject columns (d_cham ×1e5, S_cos) plus the mean over subjects
    metrics_<split>.json  per-subject means and per-frame values (read by ``fite demo``)
    errors_<split>.png    Fig. 4-like renders: avatar and base coloured by the distance of each point to
                          the nearest scan point (0 → ``ERROR_VMAX_M``), beside the scan
    measure_cache/        every measurement, keyed by a hash of its inputs (:mod:`fite.eval.measure_cache`):
                          evaluating the run again beside a baseline meshes only the baseline's frames

With several runs the files go to the first run's report folder (or ``out_dir``) as
``metrics_<split>_compare.*`` and ``errors_<split>_compare.png``, so a single-run report stays as it is.

The frames come from a :class:`FrameSource`: by default a split of every trained subject; with
``subject`` one subject of the runs (a trained one, or an outfit ``fite fit`` fitted), and with
``scans`` a folder of new frame files of that subject instead of its split. Such a report is named
after the folder, ``metrics_scans-<folder name>.*`` and ``errors_scans-<folder name>.png``, beside the
split reports (:attr:`FrameSource.name`); the protocol is the same.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fite._util.io import atomic_write
from fite.avatar.animate import collect_metrics, frame_jobs, measure_frames, predict, spaced_frames
from fite.avatar.config import AvatarConfig
from fite.avatar.methods import AvatarNetworks, MethodSubject
from fite.avatar.train import TrainFrame, to_train_frame
from fite.data import NEEDS, Subject, read_frame
from fite.data.subject import SPLITS
from fite.errors import ConfigError, DataError, ShapeError
from fite.geometry.knn import KDTree
from fite.template.implicit_runs import IMPLICIT_METHODS

log = logging.getLogger(__name__)

__all__ = [
    "ERROR_VMAX_M", "ERROR_CMAP", "METHOD_LABELS", "TableRow", "SubjectMetrics", "EvaluationResult", "FrameSource",
    "evaluate_run", "evaluate_runs", "distance_colors", "colorbar_strip", "metrics_table", "comparisons",
    "run_rows", "SINGLE_ROWS", "spaced_frames",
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
MAX_POISSON_DEPTH = 16
"""PoissonSettings' largest octree depth."""
_FLOAT_FMT = ".10g"
POP = "pop"
"""``method`` of a POP-baseline run: its base output is the posed body, so another run's base is preferred."""
BODY_BASED = (POP, *IMPLICIT_METHODS)
"""Methods without a template (POP, SNARF, SCANimate): their base output is the posed body."""


@dataclass(frozen=True)
class TableRow:
    """One method row of the table, and where its values live.

    Attributes:
        label: the row's label, e.g. "fite (avatar)" or "fite (runs/demo)".
        short: its name in ratio rows, the printed summary and the frame lists, e.g. "avatar", "pop".
        field: suffix of its SubjectMetrics keys ("" → chamfer/cos, "base" → chamfer_base/cos_base).
        prefix: of its CSV and JSON columns ("" → chamfer_x1e5, "pop_" → pop_chamfer_x1e5).
        run: whether the row is a trained run's avatar (not the base or the naked body).
    """

    label: str
    short: str
    field: str
    prefix: str
    run: bool = False

    @property
    def keys(self) -> tuple[str, str]:
        """The SubjectMetrics keys (Chamfer, S_cos) of the row."""
        sfx = f"_{self.field}" if self.field else ""
        return f"chamfer{sfx}", f"cos{sfx}"


SINGLE_ROWS = {"minimal": TableRow(METHOD_LABELS["minimal"], "minimal body", "minimal", "minimal_"),
               "base": TableRow(METHOD_LABELS["base"], "base", "base", "base_"),
               "fite": TableRow(METHOD_LABELS["fite"], "avatar", "", "", run=True)}
"""The rows of a single-run evaluation, by METHOD_LABELS key."""


@dataclass(frozen=True)
class SubjectMetrics:
    """Per-frame paper metrics of one subject on one split.

    Attributes:
        name: subject name.
        folder: the split's folder of this subject.
        frames: names of the evaluated frames (those whose Poisson meshes succeeded), in order.
        chamfer: (T,) float64 avatar Chamfer, unitless (×1e5 gives the paper's unit); of the first run
            when several are compared.
        cos: (T,) float64 avatar normal consistency S_cos.
        chamfer_base: (T,) float64 Chamfer of the base output.
        cos_base: (T,) float64 S_cos of the base output.
        skipped: frames selected but not evaluated (MeshError).
        chamfer_minimal: (T,) float64 Chamfer of the naked LBS-posed body, or None when not measured.
        cos_minimal: (T,) float64 its S_cos, or None.
        more: (T,) float64 values of the further runs compared, by key (``chamfer_<field>``,
            ``cos_<field>`` of their TableRow).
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
    more: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)

    @property
    def methods(self) -> tuple[str, ...]:
        """Measured methods, in table order ("minimal" first when present, then "base", "fite")."""
        return tuple(m for m in METHOD_LABELS if self.values(SINGLE_ROWS[m].keys[0]) is not None)

    def values(self, key: str) -> np.ndarray | None:
        """Per-frame values of ``key``: a field (e.g. "chamfer", "cos_base") or a compared run's."""
        return self.more[key] if key in self.more else getattr(self, key)

    def mean(self, key: str) -> float:
        """Mean of the values of ``key`` (e.g. "chamfer", "cos_base"); NaN when empty or not measured."""
        v = self.values(key)
        return float(np.mean(v)) if v is not None and len(v) else float("nan")


@dataclass(frozen=True)
class EvaluationResult:
    """What :func:`evaluate_run` / :func:`evaluate_runs` measured and wrote.

    Attributes:
        split: the evaluated split, or ``scans-<folder name>`` (:attr:`FrameSource.name`).
        subjects: one SubjectMetrics per subject of the run, in the run's order.
        table: the markdown table (also in ``paths["md"]``).
        paths: written files by kind: "csv", "md", "json", "png".
        skipped: frames skipped over all subjects (MeshError).
        rows: the table's method rows, in table order.
    """

    split: str
    subjects: tuple[SubjectMetrics, ...]
    table: str
    paths: dict[str, Path]
    skipped: int
    rows: tuple[TableRow, ...] = ()

    @property
    def comparisons(self) -> list[tuple[TableRow, TableRow]]:
        """(numerator, denominator) of the table's ratio rows (:func:`comparisons`)."""
        return comparisons(self.rows)

    def ratios(self, num: TableRow, den: TableRow) -> list[float]:
        """Per subject, the mean Chamfer of row ``num`` over that of row ``den``."""
        return [s.mean(num.keys[0]) / s.mean(den.keys[0]) for s in self.subjects]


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


def default_rows(subjects: Sequence[SubjectMetrics]) -> list[TableRow]:
    """The rows of a single-run table: the methods every subject measured, in table order."""
    return [SINGLE_ROWS[m] for m in METHOD_LABELS if all(m in s.methods for s in subjects)]


def comparisons(rows: Sequence[TableRow]) -> list[tuple[TableRow, TableRow]]:
    """(numerator, denominator) of the ratio rows: every run against the base, then every later run
    against the first."""
    runs = [r for r in rows if r.run]
    bases = [r for r in rows if r.field == "base"]
    return [(r, b) for r in runs for b in bases] + [(r, runs[0]) for r in runs[1:]]


def _cells(subjects: Sequence[SubjectMetrics], row: TableRow) -> list[str]:
    """Label, per-subject mean d_cham ×1e5 and S_cos, and their means over subjects."""
    kc, ks = row.keys
    cham = [s.mean(kc) * 1e5 for s in subjects]
    cos = [s.mean(ks) for s in subjects]
    cells = [row.label]
    for c, k in zip(cham, cos, strict=True):
        cells += [_fmt(c, 3), _fmt(k, 4)]
    return cells + [_fmt(float(np.mean(cham)), 3), _fmt(float(np.mean(cos)), 4)]


def _ratio_cells(subjects: Sequence[SubjectMetrics], num: TableRow, den: TableRow) -> list[str]:
    """Per subject the d_cham ratio and S_cos difference of row ``num`` against row ``den``."""
    (nc, ns), (dc, ds) = num.keys, den.keys
    ratios = [s.mean(nc) / s.mean(dc) for s in subjects]
    cells = [f"{num.short} / {den.short} (d_cham ratio; S_cos difference)"]
    for s, q in zip(subjects, ratios, strict=True):
        cells += [f"{_fmt(q, 2)}×", f"{s.mean(ns) - s.mean(ds):+.4f}"]
    return cells + [f"{_fmt(float(np.mean(ratios)), 2)}×", ""]


def metrics_table(subjects: Sequence[SubjectMetrics], *, split: str = "test",
                  rows: Sequence[TableRow] | None = None, frames_from: str | None = None) -> str:
    """Markdown table in the paper's layout: method rows, per subject d_cham ×1e5 and S_cos, and a mean;
    then the ratio rows (:func:`comparisons`) and the frames where a run is worse than the base.

    The mean column is the mean over subjects of the per-subject means (each subject counts once).
    ``rows`` defaults to the single-run rows the subjects measured (:func:`default_rows`); the caption
    names the frames ``frames_from`` (default "the <split> split").
    """
    rows = list(rows) if rows is not None else default_rows(subjects)
    head = ["method"]
    for s in subjects:
        head += [f"{s.name} d_cham ×1e5 ↓", f"{s.name} S_cos ↑"]
    head += ["mean d_cham ×1e5 ↓", "mean S_cos ↑"]
    table = [head, *(_cells(subjects, r) for r in rows),
             *(_ratio_cells(subjects, n, d) for n, d in comparisons(rows))]
    lines = ["| " + " | ".join(c) + " |" for c in table]
    lines.insert(1, "|" + "|".join([":---"] + ["---:"] * (len(head) - 1)) + "|")
    counts = ", ".join(f"{s.name} {len(s.frames)}" + (f" (+{s.skipped} skipped)" if s.skipped else "")
                       for s in subjects)
    caption = (f"Paper protocol (method §5) on {frames_from or f'the {split} split'}: Poisson meshes, "
               f"bbox-normalised Chamfer d_cham ×10⁵ (lower is better) and normal consistency S_cos (higher "
               f"is better); the mean is over subjects. Frames: {counts}.")
    worse = "".join(worse_than_base(subjects, n, d) for n, d in comparisons(rows) if d.field == "base")
    return "\n".join(lines) + "\n\n" + caption + "\n" + worse


def worse_than_base(subjects: Sequence[SubjectMetrics], row: TableRow = SINGLE_ROWS["fite"],
                    base: TableRow = SINGLE_ROWS["base"]) -> str:
    """Markdown list of every frame whose Chamfer of ``row`` (the avatar) exceeds the base's ("" when
    there is none)."""
    kc, kb = row.keys[0], base.keys[0]
    items = [f"- {s.name} {name}: {row.short} {1e5 * a:.3f} vs base {1e5 * b:.3f} ({a / b:.2f}×)"
             for s in subjects
             for name, a, b in zip(s.frames, s.values(kc), s.values(kb), strict=True) if a > b]
    if not items:
        return ""
    n = sum(len(s.frames) for s in subjects)
    who = "the avatar is worse than its base" if row == SINGLE_ROWS["fite"] else f"{row.short} is worse than the base"
    return f"\nFrames where {who} ({len(items)} of {n}):\n\n" + "\n".join(items) + "\n"


def _columns(rows: Sequence[TableRow]) -> list[tuple[str, str, float]]:
    """(column name, SubjectMetrics key, scale) of the rows: the runs first, then base, naked body."""
    cols = []
    for r in sorted(rows, key=lambda r: (not r.run, r.field == "minimal")):
        kc, ks = r.keys
        cols += [(f"{r.prefix}chamfer_x1e5", kc, 1e5), (f"{r.prefix}cos_sim", ks, 1.0)]
    return cols


def _write_csv(path: Path, subjects: Sequence[SubjectMetrics], rows: Sequence[TableRow]) -> None:
    cols = _columns(rows)
    with atomic_write(path, "w") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["subject", "frame"] + [c for c, _, _ in cols])
        for s in subjects:
            for t, name in enumerate(s.frames):
                w.writerow([s.name, name] + [format(float(s.values(k)[t] * k_scale), _FLOAT_FMT)
                                             for _, k, k_scale in cols])


def _json_float(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _write_json(path: Path, subjects: Sequence[SubjectMetrics], settings: dict,
                rows: Sequence[TableRow]) -> None:
    """Per subject: ``mean_<column>`` (None when no frame was evaluated) and the per-frame ``<column>``."""
    blob: dict = {"settings": settings, "subjects": {}}
    cols = _columns(rows)
    for s in subjects:
        entry = {"folder": s.folder, "num_frames": len(s.frames), "skipped": s.skipped}
        entry.update({f"mean_{c}": _json_float(s.mean(k) * scale) for c, k, scale in cols})
        entry["frames"] = list(s.frames)
        entry.update({c: (s.values(k) * scale).tolist() for c, k, scale in cols})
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


Avatar = tuple[AvatarNetworks, torch.Tensor, MethodSubject]
"""(model, features (C, N), subject) of one run's avatar of one subject."""


def _error_row(avatars: Sequence[tuple[str, Avatar]], base: Avatar, fr: TrainFrame, views: list,
               size: int, vmax: float, cmap: str) -> tuple[list[np.ndarray], list[str]]:
    """Renders [each avatar, base, scan] per view of one frame, one framing for the row; ``avatars``
    are (name in the labels, avatar)."""
    from fite.viz import frame_views, render_points

    pose, transl = fr.pose[None], fr.transl[None]
    preds = [predict(*a, pose, transl) for _, a in avatars] + [predict(*base, pose, transl, base=True)]
    gt = (fr.points + fr.transl).numpy()
    clouds = [(p.x[0].numpy(), p.n[0].numpy()) for p in preds]
    cols, dists = zip(*(distance_colors(x, gt, vmax=vmax, cmap=cmap) for x, _ in clouds), strict=True)
    framing = frame_views([c[0] for c in clouds] + [gt], views, size)
    radii = [_splat_radius(x, framing.pixels_per_metre, size) for x in [c[0] for c in clouds] + [gt]]
    names = [n for n, _ in avatars] + ["base"]
    heads = [f"{base[2].name} {fr.name} {names[0]}"] + names[1:]
    imgs, labels = [], []
    for view in views:
        for (x, n), c, r in zip(clouds, cols, radii[:-1], strict=True):
            imgs.append(render_points(x, n, colors=c, view=view, size=size, framing=framing, radius=r,
                                      ambient=ERROR_AMBIENT))
        imgs.append(render_points(gt, fr.normals.numpy(), view=view, size=size, framing=framing,
                                  radius=radii[-1]))
        labels += [f"{h} {1e3 * d.mean():.1f} mm" for h, d in zip(heads, dists, strict=True)]
        labels.append(f"scan ({view.name})")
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


# ----------------------------------------------------------------------------------- runs
@dataclass(frozen=True)
class _Run:
    """A loaded run and its table row."""

    path: Path
    cfg: AvatarConfig
    extra: dict
    model: AvatarNetworks
    feats: torch.Tensor
    datas: list[MethodSubject]
    row: TableRow

    def avatar(self, i: int) -> Avatar:
        """The run's avatar of its ``i``-th subject."""
        return self.model, self.feats[i], self.datas[i]


def _check_settings(split: str, max_frames: int | None, num_samples: int, poisson_depth: int,
                    workers: int, render_frames: int, render_size: int) -> None:
    """Refuse out-of-range settings before any slow work (ConfigError)."""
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


def _run_name(path: Path) -> str:
    """A run folder as the table names it: its parent and its own name (``runs/demo``)."""
    return Path(*path.resolve().parts[-2:]).as_posix()


def _slug(text: str) -> str:
    """Lower-case letters, digits and ``_`` (a column-name part)."""
    return re.sub(r"[^0-9a-z]+", "_", text.lower()).strip("_") or "run"


def run_rows(paths: Sequence[Path], methods: Sequence[str]) -> list[TableRow]:
    """The table rows of compared runs, ``method (runs/name)``; each is named (ratio rows, columns) by its
    method where that is unique among the runs, else by method and folder, else also its position."""
    labels = [f"{m} ({_run_name(p)})" for m, p in zip(methods, paths, strict=True)]
    keys = [_slug(m) for m in methods]
    if len(set(keys)) < len(keys):
        keys = [_slug(f"{m}_{p.resolve().name}") for m, p in zip(methods, paths, strict=True)]
    if len(set(keys)) < len(keys):
        keys = [f"{k}_{i + 1}" for i, k in enumerate(keys)]
    keys = [f"run_{k}" if k in ("base", "minimal") else k for k in keys]
    shorts = [m if methods.count(m) == 1 else lb for m, lb in zip(methods, labels, strict=True)]
    return [TableRow(lb, sh, "" if i == 0 else k, f"{k}_", run=True)
            for i, (lb, sh, k) in enumerate(zip(labels, shorts, keys, strict=True))]


def _load_runs(paths: Sequence[Path], overrides: list[str], device: torch.device | str = "cpu",
               subject: str | None = None) -> list[_Run]:
    """Load every run (its networks on ``device``), after checking (from their configs alone) that they share
    their subjects; with ``subject``, only that each trained it (a one-outfit baseline beside a
    multi-outfit avatar; a subject ``fite fit`` fitted is found later, by :func:`_avatars_of`).

    Raises:
        ConfigError: a run given twice. DataError: runs whose subjects differ (or one without ``subject``),
        or a run that cannot load.
    """
    from fite.avatar.run import RunFolder, load_run
    from fite.template.implicit_runs import load_implicit_run

    seen = [p.resolve() for p in paths]
    for i, p in enumerate(seen):
        if p in seen[:i]:
            raise ConfigError(f"{paths[i]}: run given twice; compare different runs")
    names = [[Subject(s).name for s in _facts(p, overrides)["subjects"]] for p in paths]
    if subject is not None and len(paths) > 1:
        missing = [p for p, n in zip(paths, names, strict=True) if subject not in n and not RunFolder(Path(p)).has_fit(subject)]
        if missing:
            raise DataError(f"{missing[0]}: no subject {subject!r} (trained: {', '.join(names[paths.index(missing[0])])}); "
                            "every compared run needs the evaluated subject")
    for p, n in zip(paths[1:], names[1:], strict=True):
        if subject is None and n != names[0]:
            raise DataError(f"{paths[0]} has subjects {', '.join(names[0])} but {p} has {', '.join(n)}; "
                            "compared runs need the same subjects in the same order")
    loaded = [load_implicit_run(p, device=device) or load_run(p, overrides=overrides, device=device) for p in paths]
    methods = [cfg.method for cfg, *_ in loaded]
    rows = run_rows(paths, methods) if len(paths) > 1 else [_single_row(methods[0])]
    return [_Run(p, *run, row) for p, run, row in zip(paths, loaded, rows, strict=True)]


def _facts(path: Path, overrides: list[str]) -> dict:
    """A run's recorded facts (subjects, preset, ...), whatever its method."""
    from fite.avatar.run import RunFolder, run_config
    from fite.template.implicit_runs import implicit_method, run_method

    method = run_method(path)
    if method is not None:
        return implicit_method(method).load_config(RunFolder(Path(path)).config_path)[1]
    return run_config(path, overrides=overrides)[1]


def _base_run(runs: Sequence[_Run]) -> _Run:
    """The run whose base output is the table's base: the first with a template (not POP, SNARF or SCANimate)."""
    return next((r for r in runs if r.cfg.method not in BODY_BASED), runs[0])


def _single_row(method: str) -> TableRow:
    """The avatar row of a single-run evaluation: "fite (avatar)", or the baseline's name."""
    if method == "fite":
        return SINGLE_ROWS["fite"]
    return dataclasses.replace(SINGLE_ROWS["fite"], label=f"{method} (avatar)", short=method)


def _base_row(runs: Sequence[_Run], base: _Run) -> TableRow:
    """The base row; with several runs its label says whose base it is."""
    what = "posed body at the points" if base.cfg.method in BODY_BASED else "LBS-posed template"
    if len(runs) == 1:
        return SINGLE_ROWS["base"] if base.cfg.method not in BODY_BASED else \
            dataclasses.replace(SINGLE_ROWS["base"], label=f"base ({what})")
    return dataclasses.replace(SINGLE_ROWS["base"], label=f"base ({what} of {_run_name(base.path)})")


@dataclass(frozen=True)
class FrameSource:
    """Which frames an evaluation measures.

    Attributes:
        split: the split read from each subject folder (one of ``SPLITS``); unused with ``scans``.
        subject: only this subject of the runs (trained, or fitted by ``fite fit``); None: every
            trained subject. Required with ``scans``.
        scans: a folder of frame files (``*.npz``, fite's frame format with pose, transl, scan_pc and
            scan_n) of ``subject``, measured instead of its split; None for the split.
    """

    split: str = "test"
    subject: str | None = None
    scans: Path | None = None

    def __post_init__(self) -> None:
        if self.scans is not None:
            object.__setattr__(self, "scans", Path(self.scans))
            if self.subject is None:
                raise ConfigError(f"--scans {self.scans}: give the subject the scans are of (--subject)")
        elif self.split not in SPLITS:
            raise ConfigError(f"split {self.split!r} is unknown; expected one of {', '.join(SPLITS)}")

    @property
    def name(self) -> str:
        """The report files' part: the split, or ``scans-<folder name>`` (``scans-<parent>-<folder name>``
        for a folder named like a split, e.g. another subject folder's ``test``, so two such reports
        do not overwrite each other)."""
        if self.scans is None:
            return self.split
        folder = self.scans.resolve()
        return f"scans-{folder.parent.name}-{folder.name}" if folder.name in SPLITS else f"scans-{folder.name}"

    @property
    def description(self) -> str:
        """How the table's caption names the frames."""
        return f"the {self.split} split" if self.scans is None else f"the scans in {self.scans}"

    def folder(self, subject: Subject) -> Path:
        """The folder of ``subject``'s frames."""
        return subject.root / self.split if self.scans is None else self.scans

    def frame_paths(self, subject: Subject) -> list[Path]:
        """``subject``'s frame files, sorted; refused when there are none (before any slow work).

        Raises:
            DataError: no frames in the split, or a scans folder that is missing or holds no ``*.npz``.
        """
        if self.scans is None:
            paths = subject.frame_paths(self.split)
            if not paths:
                raise DataError(f"{subject.root / self.split}: no {self.split} frames of subject {subject.name}; "
                                f"cannot evaluate split {self.split!r}")
            return paths
        if not self.scans.is_dir():
            raise DataError(f"{self.scans}: folder not found; --scans needs a folder of frame files")
        paths = sorted(self.scans.glob("*.npz"))
        if not paths:
            raise DataError(f"{self.scans}: no frame files (*.npz) of subject {subject.name}; --scans needs "
                            "fite frames (pose, transl, scan_pc, scan_n)")
        return paths


@dataclass(frozen=True)
class _Selected:
    """One evaluated subject: its folder of frames, the frames and every run's avatar of it, in run order."""

    subject: Subject
    folder: Path
    frames: list[TrainFrame]
    avatars: list[Avatar]


def _avatars_of(runs: Sequence[_Run], name: str) -> tuple[list[Avatar], Subject]:
    """Every run's avatar of subject ``name`` (trained or fitted) and its subject folder."""
    from fite.avatar.run import RunFolder, find_subject

    avatars, subject = [], None
    for r in runs:
        sd, g, subj = find_subject(RunFolder(r.path), name, r.extra, r.datas, r.feats, r.cfg, r.model)
        avatars.append((r.model, g, sd))
        subject = subject or subj
    return avatars, subject


def _warn_other_body(scans: Path | None, subject: Subject) -> None:
    """Warn when the scans lie in a subject folder of another body: their poses are relative to that
    body's rest pose, so the avatar's body would be posed wrongly (frames name no body themselves)."""
    theirs = scans.parent / "body.npz" if scans is not None else None
    if theirs is None or not theirs.is_file() or theirs.resolve() == subject.body_path.resolve():
        return
    from fite.body import SkinnedBody

    other = SkinnedBody.load(theirs).hash
    if other != subject.body.hash:
        log.warning("%s: body %s, but %s's body is %s; the scans' poses are read on %s's body",
                    theirs, other, subject.name, subject.body.hash, subject.name)


def _select(runs: Sequence[_Run], source: FrameSource, max_frames: int | None) -> list[_Selected]:
    """The evaluated subjects with their frames (whole scans as ground truth) and avatars; every frame
    file is listed and the chosen ones read before any slow work.

    Raises:
        DataError: no frames (:meth:`FrameSource.frame_paths`), an unknown subject, or a frame file that
            lacks a field or cannot be read (naming the file).
    """
    gt_cfg = AvatarConfig(scan_points=0)  # the whole scan is the ground truth (to_train_frame reads no other key)
    if source.subject is None:
        subjects = [Subject(p) for p in runs[0].extra["subjects"]]
        avatars = [[r.avatar(i) for r in runs] for i in range(len(subjects))]
    else:
        found, subject = _avatars_of(runs, source.subject)
        subjects, avatars = [subject], [found]
        _warn_other_body(source.scans, subject)
    paths = [spaced_frames(source.frame_paths(s), max_frames) for s in subjects]
    rng = np.random.default_rng(0)  # unused: scan_points=0 keeps every point
    return [_Selected(s, source.folder(s),
                      [to_train_frame(read_frame(p, needs=NEEDS["avatar"], num_joints=s.num_joints), 0, gt_cfg, rng)
                       for p in ps], av)
            for s, ps, av in zip(subjects, paths, avatars, strict=True)]


def _subject_jobs(runs: Sequence[_Run], base: int, sel: _Selected, minimal_body: bool) -> list[dict]:
    """Frame jobs of one subject carrying every run's avatar (keys: the rows' fields); ``base`` is the
    position of the run whose base output is measured."""
    (first, *rest), (a0, *others) = runs, sel.avatars
    return frame_jobs(*a0, sel.frames, minimal_body=minimal_body, key=first.row.field,
                      others={r.row.field: a for r, a in zip(rest, others, strict=True)},
                      base=runs[base].row.field)


def _subject_metrics(sel: _Selected, measured: list, rows: Sequence[TableRow]) -> SubjectMetrics:
    """SubjectMetrics of one subject's rows from its measured frames (failed ones logged and counted)."""
    minimal = any(r.field == "minimal" for r in rows)
    acc = collect_metrics(measured, minimal_body=minimal, methods=[r.field for r in rows if r.run])
    arr = {k: np.asarray(acc[k], dtype=np.float64) for r in rows for k in r.keys}
    fields = {f.name for f in dataclasses.fields(SubjectMetrics)}
    return SubjectMetrics(name=sel.subject.name, folder=str(sel.folder), frames=tuple(acc["frames"]),
                          skipped=len(sel.frames) - len(acc["frames"]),
                          **{k: v for k, v in arr.items() if k in fields},
                          more={k: v for k, v in arr.items() if k not in fields})


def _render_frames(frames: Sequence[TrainFrame], measured: SubjectMetrics, n: int) -> list[TrainFrame]:
    """The frames drawn in the error renders: ``n`` (or the middle one) of those measured, else of all."""
    done = set(measured.frames)
    shown = [fr for fr in frames if fr.name in done] or list(frames)  # prefer frames that were measured
    return spaced_frames(shown, n) if n > 1 else [shown[len(shown) // 2]]


def _report_paths(out: Path, split: str, compare: bool) -> dict[str, Path]:
    """Where the report goes; several runs get ``_compare`` names, so a run's own report stays."""
    sfx = "_compare" if compare else ""
    return {k: out / f"{stem}_{split}{sfx}.{k}" for k, stem in
            (("csv", "metrics"), ("md", "metrics"), ("json", "metrics"), ("png", "errors"))}


def _settings(runs: Sequence[_Run], base: _Run, overrides: list[str], **kw) -> dict:
    """The JSON's ``settings``: the evaluation's keywords and, per run, its folder and novelty gate."""
    if len(runs) == 1:
        return {"run": str(runs[0].path.resolve()), **kw, "novelty_gate": runs[0].cfg.novelty_gate,
                "overrides": overrides}
    return {"runs": [str(r.path.resolve()) for r in runs], **kw,
            "rows": {r.row.prefix.rstrip("_"): r.row.label for r in runs},
            "methods": [r.cfg.method for r in runs], "base": str(base.path.resolve()),
            "novelty_gate": [r.cfg.novelty_gate for r in runs], "overrides": overrides}


# ----------------------------------------------------------------------------------- entry
def evaluate_run(run_dir: str | Path, **kwargs: Any) -> EvaluationResult:
    """Evaluate every subject of one trained run on one split (paper protocol) and write the report:
    :func:`evaluate_runs` of that run alone (same keywords; ``metrics_<split>.*``, columns
    ``chamfer_x1e5``, ``base_chamfer_x1e5``, ...)."""
    return evaluate_runs([run_dir], **kwargs)


def evaluate_runs(run_dirs: Sequence[str | Path], *, split: str = "test", max_frames: int | None = None,
                  poisson_depth: int = 9, num_samples: int = 200_000, out_dir: str | Path | None = None,
                  seed: int = 0, render_frames: int = 1, views: Sequence[str] = ("front",),
                  render_size: int = 256, error_vmax: float = ERROR_VMAX_M, cmap: str = ERROR_CMAP,
                  minimal_body: bool = False, progress: bool = True,
                  overrides: Sequence[str] | None = None, workers: int = 1, subject: str | None = None,
                  scans: str | Path | None = None, cache: bool = True,
                  device: torch.device | str = "cpu") -> EvaluationResult:
    """Evaluate one or more trained runs of the same subjects on one split (paper protocol), in one table.

    Args:
        run_dirs: ``runs/<name>`` folders with config.yaml and a checkpoint; several must have the same
            subject names in the same order, or, with ``subject``, each that subject. The frames are picked
            from the first run's subject folders.
        split: one of ``fite.data.subject.SPLITS``.
        max_frames: evaluate at most this many frames per subject, evenly spaced; None for all.
        poisson_depth: octree depth of the Poisson meshes (9 = the paper-protocol meshes).
        num_samples: surface samples per mesh for the metrics (200000 in the paper).
        out_dir: report folder (default the first run's ``report``); several runs write
            ``metrics_<split>_compare.*`` and ``errors_<split>_compare.png`` there.
        seed: seed of the surface sampling.
        render_frames: frames per subject in the error renders (the middle evaluated ones).
        views: view names of the error renders ("front", "side", ...).
        render_size: pixels per rendered picture (square).
        error_vmax: distance at the top of the error colour scale, metres.
        cmap: matplotlib colormap of the error renders.
        minimal_body: also measure the naked body posed by LBS (a table row of its own).
        progress: show a tqdm bar over the frames.
        overrides: ``key=value`` settings applied to every run's config before loading (inference
            settings such as ``novelty_gate=false``).
        workers: processes that mesh and measure frames side by side (the numbers do not depend on it).
        subject: evaluate only this subject of the runs, a trained one or an outfit ``fite fit`` fitted
            (None: every trained subject).
        scans: a folder of frame files of ``subject`` measured instead of its split; the files are
            then ``metrics_scans-<folder name>.*`` (:class:`FrameSource`).
        cache: keep every measurement in ``<out_dir>/measure_cache`` (:class:`fite.eval.MeasureCache`)
            and read those of the same arrays and settings from there, so evaluating a run again beside
            another re-meshes only the new run's frames.
        device: where the networks run (the meshing and measuring run on the CPU).

    Returns:
        EvaluationResult with the metrics, the table and the written paths; with several runs the
        SubjectMetrics' ``chamfer``/``cos`` are the first run's and ``more`` holds the others'.

    Raises:
        ConfigError: for an unknown split, out-of-range settings, a run given twice, or ``scans``
            without ``subject``.
        DataError: when a run cannot be loaded, the runs' subjects differ, a subject is unknown or has
            no frames in the split (or the scans folder none), or a frame lacks a needed field.
    """
    from tqdm import tqdm

    from fite.geometry.poisson import PoissonSettings
    from fite.viz import parse_views, save_png

    _check_settings(split, max_frames, num_samples, poisson_depth, workers, render_frames, render_size)
    source = FrameSource(split, subject, Path(scans) if scans is not None else None)
    view_list = parse_views(",".join(views))
    paths = [Path(r) for r in run_dirs]
    if not paths:
        raise ConfigError("no run to evaluate; expected at least one run folder")
    overrides = list(overrides or ())
    runs = _load_runs(paths, overrides, device, subject)
    base = _base_run(runs)
    base_at = next(k for k, r in enumerate(runs) if r is base)
    rows = ([SINGLE_ROWS["minimal"]] if minimal_body else []) + [_base_row(runs, base)] + [r.row for r in runs]
    selected = _select(runs, source, max_frames)
    poisson = PoissonSettings(depth=poisson_depth, full_depth=min(PoissonSettings.full_depth, poisson_depth))
    jobs = [_subject_jobs(runs, base_at, sel, minimal_body) for sel in selected]
    out = Path(out_dir) if out_dir is not None else paths[0] / "report"
    bar = tqdm(total=sum(len(sel.frames) for sel in selected), disable=not progress, desc="fite evaluate",
               unit="frame")
    flat = measure_frames([j for js in jobs for j in js], workers=workers, on_result=lambda: bar.update(1),
                          num_samples=num_samples, seed=seed, poisson=poisson,
                          cache=str(out / "measure_cache") if cache else None)
    bar.close()
    results, renders, at = [], [], 0
    names = [runs[0].cfg.method] if len(runs) == 1 else [r.row.short for r in runs]
    for sel in selected:
        res = _subject_metrics(sel, flat[at:at + len(sel.frames)], rows)
        at += len(sel.frames)
        results.append(res)
        avatars = list(zip(names, sel.avatars, strict=True))
        renders += [_error_row(avatars, sel.avatars[base_at], fr, view_list, render_size, error_vmax, cmap)
                    for fr in _render_frames(sel.frames, res, render_frames)]
    skipped = sum(r.skipped for r in results)
    if skipped:
        log.warning("%d frame(s) of %s not evaluated (Poisson mesh failed)", skipped, source.description)
    table = metrics_table(results, split=split, rows=rows, frames_from=source.description)
    files = _report_paths(out, source.name, len(runs) > 1)
    _write_csv(files["csv"], results, rows)
    with atomic_write(files["md"], "w") as f:
        f.write(table)
    where = {} if source.scans is None else {"scans": str(source.scans.resolve())}
    where.update({"subject": subject} if subject is not None else {})
    settings = _settings(runs, base, overrides, split=source.name, **where, max_frames=max_frames,
                         poisson_depth=poisson_depth, num_samples=num_samples, seed=seed,
                         minimal_body=minimal_body, ground_truth="whole scan", error_vmax_m=error_vmax,
                         cmap=cmap)
    _write_json(files["json"], results, settings, rows)
    ncols = (len(runs) + 2) * len(view_list)
    save_png(files["png"], _error_sheet(renders, ncols, source.name, error_vmax, cmap))
    return EvaluationResult(source.name, tuple(results), table, files, skipped, tuple(rows))
