"""The demo's ``report/index.md``: stage times against the budget, metric tables, checked pictures.

Every picture is copied into ``report/`` and checked: it exists, is at least ``MIN_SIZE`` pixels on
each side and is not blank (at least ``MIN_FOREGROUND`` of its pixels differ from the background,
taken as the most common border colour). ``pictures.png`` tiles them all for a quick look.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fite._util.io import atomic_write
from fite.config import FiteConfig
from fite.machine import machine_line

__all__ = ["PictureCheck", "check_picture", "collect_pictures", "write_report"]

MIN_SIZE = 128
MIN_FOREGROUND = 0.05


@dataclass(frozen=True)
class PictureCheck:
    path: str
    caption: str
    width: int
    height: int
    foreground: float

    @property
    def ok(self) -> bool:
        return min(self.width, self.height) >= MIN_SIZE and self.foreground >= MIN_FOREGROUND


def _read_rgb(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        im.seek(0)  # a GIF's first frame
        return np.asarray(im.convert("RGB"))


def foreground_fraction(img: np.ndarray, tol: int = 12) -> float:
    """Fraction of pixels farther than ``tol`` (max channel difference) from the background colour,
    the most common colour of the picture's border."""
    border = np.concatenate([img[0], img[-1], img[:, 0], img[:, -1]]).astype(np.int64)
    keys = (border[:, 0] << 16) | (border[:, 1] << 8) | border[:, 2]
    vals, counts = np.unique(keys, return_counts=True)
    bg = vals[counts.argmax()]
    bg_rgb = np.array([(bg >> 16) & 255, (bg >> 8) & 255, bg & 255])
    diff = np.abs(img.astype(np.int64) - bg_rgb).max(axis=-1)
    return float((diff > tol).mean())


def check_picture(path: Path, caption: str) -> PictureCheck:
    img = _read_rgb(path)
    return PictureCheck(path.name, caption, img.shape[1], img.shape[0], foreground_fraction(img))


def collect_pictures(cfg: FiteConfig, root: Path) -> list[tuple[Path, str]]:
    """Copy the stages' pictures into ``report/``; returns (report path, caption) of those found."""
    rep, data = root / "report", root / "data"
    outfits = cfg.synth.outfits
    wanted: list[tuple[Path, str, str]] = [(rep / "body.png", "body.png", "The Anny adult body (front, side)")]
    wanted += [(data / o / "preview.png", f"synth_{o}.png", f"Synthetic scans of `{o}` (front, side)")
               for o in outfits]
    wanted += [(data / outfits[0] / "fite" / f"skinning_{v}.png", f"skinning_{v}.png",
                f"Stage 0: diffused skinning field, {v} slice") for v in ("front", "side")]
    wanted += [(data / o / "fite" / "template.png", f"template_{o}.png",
                f"Stage 1: implicit template of `{o}` (canonical, and posed vs scans)") for o in outfits]
    wanted.append((rep / "loss_curves.png", "loss_curves.png", "Stage 2: training loss curves"))
    wanted += [(rep / f"errors_{s}.png", f"errors_{s}.png",
                f"Predictions vs ground truth, coloured by error ({s} split)") for s in cfg.evaluation.splits]
    if cfg.baselines:
        wanted += [(rep / f"errors_{s}_compare.png", f"errors_{s}_compare.png",
                    f"fite and {', '.join(cfg.baselines)} side by side, coloured by error ({s} split)")
                   for s in cfg.evaluation.splits]
        wanted += [(root / "baselines" / "pop" / "report" / "uv_layout.png", "pop_uv_layout.png",
                    "POP's UV query grid of the body, coloured by rest position")] if "pop" in cfg.baselines else []
    wanted += [(root / "outputs" / f"animate-{o}" / "animation.gif", f"animation_{o}.gif",
                f"Animated avatar, `{o}` ({cfg.synth.motion}, 40 frames)") for o in outfits]
    found = []
    for src, name, caption in wanted:
        if src.is_file():
            dst = rep / name
            if src.resolve() != dst.resolve():
                shutil.copyfile(src, dst)
            found.append((dst, caption))
    return found


def _stage_table(cfg: FiteConfig, stages) -> list[str]:
    lines = ["| stage | budget (min) | measured (min) | peak RSS (GB) |", "|---|---:|---:|---:|"]
    for s in stages:
        b = cfg.budget_minutes.get(s.name)
        lines.append(f"| {s.name} | {b:g} | {s.seconds / 60:.2f} | {s.peak_rss_gb:.2f} |" if b is not None
                     else f"| {s.name} | – | {s.seconds / 60:.2f} | {s.peak_rss_gb:.2f} |")
    within = [s for s in stages if s.name != "baselines"]  # the baselines are outside the budget
    total = sum(s.seconds for s in within) / 60
    peak = max((s.peak_rss_gb for s in within), default=0.0)
    budget = f"{cfg.budget_total:g}" if cfg.budget_minutes else "–"
    lines.append(f"| **total** (without baselines) | {budget} | **{total:.2f}** | **{peak:.2f}** |")
    return lines


def write_report(cfg: FiteConfig, root: Path, stages) -> Path:
    """Write ``report/index.md`` and ``report/pictures.png``; returns the index path."""
    import torch

    from fite import __version__
    from fite.viz import contact_sheet, save_png

    rep = root / "report"
    pictures = collect_pictures(cfg, rep.parent)
    checks = [check_picture(p, c) for p, c in pictures]
    s = cfg.synth
    lines = [f"# fite demo — preset `{cfg.preset}`", "",
             f"fite {__version__}, torch {torch.__version__}, {time.strftime('%Y-%m-%d %H:%M')}. Body: Anny "
             f"adult (embedded); outfits {', '.join(f'`{o}`' for o in s.outfits)}; motion `{s.motion}` "
             f"({s.frames} frames, every {s.every}nd trains, the others test"
             f"{f'; plus {s.calibration} a-pose calibration frame(s) that train' if s.calibration else ''}) and `{s.test_motion}` "
             f"({s.test_frames} extrapolation test frames)"
             f"{f'; of each test set the {s.test_keep} evaluated frame(s) are scanned' if s.test_keep else ''}"
             f"; scans closed by screened Poisson at depth {s.poisson_depth}. {machine_line()} "
             "Settings: `demo.yaml`.", "", "## Stages", ""]
    lines += _stage_table(cfg, stages)
    lines += ["", "## Results", "",
              "Paper protocol (method §5): Poisson meshes of predicted and ground-truth points, bbox-normalised "
              "Chamfer ×10⁵ (lower is better) and normal consistency S_cos (higher is better). *base* is the "
              "LBS-posed template without pose-dependent residuals, *minimal body* the naked body posed by LBS.",
              ""]
    for split in cfg.evaluation.splits:
        md = rep / f"metrics_{split}.md"
        if md.is_file():
            lines += [f"### {split}", "", md.read_text().strip(), ""]
        compare = rep / f"metrics_{split}_compare.md"
        if cfg.baselines and compare.is_file():
            lines += [f"#### {split}: fite beside {', '.join(cfg.baselines)} (same data, frames, budget)", "",
                      compare.read_text().strip(), ""]
    lines += ["## Pictures", ""]
    for c in checks:
        flag = "" if c.ok else f" **(check failed: {c.width}×{c.height}, {100 * c.foreground:.1f}% foreground)**"
        lines += [f"![{c.caption}]({c.path})", "", f"*{c.caption}*{flag}", ""]
    index = rep / "index.md"
    with atomic_write(index, "w") as f:
        f.write("\n".join(lines) + "\n")
    with atomic_write(rep / "pictures.json", "w") as f:
        json.dump([{**c.__dict__, "ok": c.ok} for c in checks], f, indent=1)
    if pictures:
        tiles = []
        for p, _ in pictures:
            img = _read_rgb(p)
            step = max(1, int(np.ceil(max(img.shape[:2]) / 480)))
            tiles.append(np.ascontiguousarray(img[::step, ::step]))
        save_png(rep / "pictures.png", contact_sheet(tiles, ncols=4, labels=[p.name for p, _ in pictures],
                                                     title=f"fite demo ({cfg.preset}): report pictures"))
    return index
