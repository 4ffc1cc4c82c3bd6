"""``fite template``: train the implicit canonical template of a subject and extract it (stage 1, §3).

    fite template data/<subject> [--preset cpu-small|paper] [--steps N] [--correspondences pool|per-step]
                  [--set KEY=VALUE ...] [--threads N] [--resume] [--fresh]

Reads ``body.npz``, ``fite/skinning.npz`` (refused if made for another body or leg angle) and the
training scans; writes ``fite/template.npz`` (published keys + provenance), ``fite/template.ply``,
``fite/template.png`` and, under ``fite/template_run/``, checkpoints, ``log.jsonl`` and ``loss.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os

import torch

from fite import runtime
from fite._util.owned import owned_folder
from fite.data import NEEDS, Subject
from fite.errors import DataError

HELP = "stage 1: implicit canonical template (occupancy through the fixed skinning) -> template.npz"
RUN_DIR = "template_run"
RUN_KIND = "template run"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fite.template.config import PRESETS

    p.add_argument("subject", help="subject folder with body.npz, train/ and fite/skinning.npz")
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu-small",
                   help="settings (default cpu-small; paper = the published settings)")
    p.add_argument("--steps", type=int, help="optimiser steps (default: the preset's)")
    p.add_argument("--correspondences", choices=("pool", "per-step"),
                   help="reuse a per-frame correspondence pool (default) or solve every step")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one TemplateConfig setting of the preset, e.g. --set width=256 "
                        "--set lr_decay=cosine (repeatable)")
    p.add_argument("--threads", type=int,
                   help="torch threads (default: every core; use 1 when other work shares the cores, "
                        "where two threads run the MLP 3-5x slower than one)")
    p.add_argument("--leg-angle", type=float, default=15.0, help="canonical hip spread, degrees")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    g.add_argument("--fresh", action="store_true", help="delete previous checkpoints first")


def default_threads() -> int:
    """Every core: on an idle 2-core machine two threads run the cpu-small network 1.45× faster than
    one. (Runs that share the cores with other work want ``--threads 1``: there two threads fighting
    other processes run the MLP 3–5× slower than one.)"""
    return os.cpu_count() or 1


def parse_overrides(items: list[str]) -> dict:
    """``KEY=VALUE`` strings → TemplateConfig overrides, each converted to its field's type."""
    from fite.errors import ConfigError
    from fite.template.config import TemplateConfig

    defaults = {f.name: f.default for f in dataclasses.fields(TemplateConfig)}
    types = {k: type(v) for k, v in defaults.items()}
    out = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or key not in types:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE with KEY a template setting "
                              f"({', '.join(sorted(types))})")
        kind = types[key]
        try:
            if kind is bool:
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(text)
                out[key] = text.lower() in ("true", "1")
            elif kind is tuple:
                element = type(defaults[key][0]) if defaults[key] else str
                out[key] = tuple(element(x) for x in text.split(","))
            else:
                out[key] = kind(text)
                if kind is float and not math.isfinite(out[key]):
                    raise ValueError(text)
        except ValueError:
            raise ConfigError(f"--set {item!r}: {key} expects a {kind.__name__}") from None
    return out


def run(args: argparse.Namespace) -> int:
    from fite.skinning import load_skinning_field, read_field_header
    from fite.template import io
    from fite.template.build import build_template, prepare_frames
    from fite.template.config import preset

    threads = args.threads if args.threads is not None else default_threads()
    if threads is not None:
        runtime.setup(num_threads=threads)
    over = {k: v for k, v in (("steps", args.steps), ("correspondences", args.correspondences))
            if v is not None}
    over.update(parse_overrides(args.set))
    cfg = preset(args.preset, **over)  # settings first: a typo costs no loading
    subject = Subject(args.subject)
    body = subject.body
    field_path = subject.artefact_dir / "skinning.npz"
    if not field_path.is_file():
        raise DataError(f"{field_path}: file not found; run `fite skinning {args.subject}` first")
    field = load_skinning_field(field_path, body=body, leg_angle_deg=args.leg_angle)
    frames = list(subject.iter_frames("train", needs=NEEDS["template"]))
    if not frames:
        raise DataError(f"{subject.root / 'train'}: no training frames")
    run_dir = subject.artefact_dir / RUN_DIR
    with owned_folder(run_dir, RUN_KIND, legacy_marker="log.jsonl", fresh=args.fresh):
        res = build_template(body, field, frames, cfg, out_dir=run_dir,
                             generator=torch.Generator().manual_seed(args.seed),
                             progress=not args.no_progress, resume=args.resume)
    out = subject.artefact_dir / io.TEMPLATE_FILE
    settings = {"preset": args.preset, **dataclasses.asdict(cfg)}
    io.save_template(out, res, body_hash=body.hash, field_header=read_field_header(field_path),
                     settings=settings)
    io.save_ply(subject.artefact_dir / "template.ply", res.verts_mesh, res.faces_mesh)
    posed = []
    for fr in prepare_frames(body, field, frames[:: max(1, len(frames) // 3)][:3], cfg):
        posed.append((fr.name, io.posed_template(res.verts_mesh, res.weights_mesh, fr.B), fr.v, fr.f))
    io.save_picture(subject.artefact_dir / "template.png", res, posed)
    s = res.stats
    print(f"fite template: {out}: {len(res.verts_mesh)} vertices, {len(res.faces_mesh)} faces, "
          f"{len(res.verts_downsampled)} points; steps {s['steps']}, pool {s['pool_build_s']:.1f} s, "
          f"train {s['train_s']:.1f} s, extract {s['extract_s']:.1f} s, FPS {s['fps_s']:.1f} s, "
          f"total {s['total_s']:.1f} s; conditioning of frame {res.extraction_frame}")
    return 0
