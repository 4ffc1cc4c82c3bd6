"""``fite skinning``: solve the diffused skinning field of a subject's body (stage 0, method §2).

Writes ``data/<subject>/fite/skinning.npz`` (compact, with provenance) and PNG slices coloured by
dominant joint; prints the solve time, peak memory and fit errors. The body is solved once per body
hash and settings: an up-to-date file is kept unless ``--fresh`` is given.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time
from pathlib import Path

import numpy as np
import torch

from fite.data.subject import Subject
from fite.errors import DataError
from fite.geometry.sampling import sample_surface
from fite.skinning.io import read_field_header, save_skinning_field
from fite.skinning.slices import save_slices
from fite.skinning.solver import SkinningConfig, solve_skinning_field
from fite.skinning.surface import ESTIMATORS

log = logging.getLogger(__name__)

FIELD_FILE = "skinning.npz"
SURFACE_POINTS = 200_000  # dense surface points that define the "within 10 cm" storage region


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("subject", type=Path, help="subject folder holding body.npz")
    p.add_argument("--preset", choices=("tiny", "demo", "cpu-small", "paper"), default=None,
                   help="take the grid resolution of this fite preset (tiny 32, demo and cpu-small 128, "
                        "paper 256), like `fite template`/`fite train --preset`")
    p.add_argument("--resolution", type=int, default=None,
                   help="grid cells per axis (default 128, or the --preset's; the published grid is 256)")
    p.add_argument("--leg-angle", type=float, default=15.0, help="canonical hip spread, degrees")
    p.add_argument("--gradient-estimator", choices=ESTIMATORS, default="lstsq",
                   help="surface gradients: least squares (default) or the published estimator")
    p.add_argument("--fresh", action="store_true", help="solve again even if an up-to-date file exists")


def settings_of(cfg: SkinningConfig) -> dict:
    """The settings that decide whether a stored field is up to date."""
    d = dataclasses.asdict(cfg)
    for k in ("chunk_channels", "memory_budget_gb", "backend"):
        d.pop(k)
    return d


def run(args: argparse.Namespace) -> int:
    subject = Subject(args.subject)
    body = subject.body
    resolution = args.resolution
    if resolution is None:
        from fite.config import preset

        resolution = preset(args.preset).skinning.resolution if args.preset else 128
    cfg = SkinningConfig(resolution=resolution, leg_angle_deg=args.leg_angle,
                         gradient_estimator=args.gradient_estimator).validate()
    if cfg.resolution % 8:
        raise DataError(f"--resolution {cfg.resolution}: expected a multiple of 8")
    out = subject.artefact_dir / FIELD_FILE
    settings = settings_of(cfg)
    if out.is_file() and not args.fresh:
        try:
            head = read_field_header(out)
        except DataError:
            head = None
        if head and head["body_hash"] == body.hash and head["settings"] == settings:
            print(f"fite skinning: {out} is up to date for body {body.hash}; skipped (--fresh redoes it)")
            return 0
    device = torch.device("cpu")
    if args.device != "cpu":
        from fite.runtime import resolve_device

        device = resolve_device(args.device)
    t0 = time.perf_counter()
    res = solve_skinning_field(body.to(device), cfg, progress=not args.no_progress)
    field = res.field.to("cpu")
    v_c = body.posed_vertices(field.canonical_pose).detach().cpu().numpy()
    surface = sample_surface(v_c, body.faces.numpy(), SURFACE_POINTS, rng=args.seed).points
    size = save_skinning_field(out, field, np.concatenate([v_c, surface]), settings=settings)
    pngs = save_slices(field, v_c, subject.artefact_dir, prefix="skinning")
    s = res.stats
    print(f"fite skinning: {out}: {cfg.resolution}^3 x {field.num_joints} joints, solve "
          f"{s.seconds:.1f} s (cpu {s.cpu_seconds:.1f} s), peak RSS {s.peak_rss_gb:.2f} GB, "
          f"surface error {s.surface_error_vertices:.5f} (vertices) "
          f"{s.surface_error_samples:.5f} (held-out samples), |dw/dn| ratio "
          f"{s.normal_derivative_ratio:.3f} (area-uniform; {s.normal_derivative_ratio_vertices:.3f} "
          f"per vertex), stored {size['bytes'] / 1e6:.1f} MB "
          f"({size['bricks']} fine bricks), total {time.perf_counter() - t0:.1f} s")
    print(f"fite skinning: slices {', '.join(str(p) for p in pngs)}")
    return 0
