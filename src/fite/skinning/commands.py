"""stage 0: diffused skinning field of a subject's body (skinning.npz and PNG slices)

``fite skinning``: solve the diffused skinning field of a subject's body (stage 0, method §2).

Writes ``data/<subject>/fite/skinning.npz`` (compact, with provenance) and PNG slices coloured by
dominant joint; prints the solve time, peak memory and fit errors. The body is solved once per body
hash and settings: an up-to-date file is kept (``--resume``, the default) unless ``--fresh`` is given.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fite._util import stage_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fite.skinning.config import ESTIMATORS

    p.add_argument("subject", type=Path, help="subject folder holding body.npz")
    stage_args.add_config_arguments(p, "skinning")
    p.add_argument("--resolution", type=int, help="grid cells per axis (the same as --set resolution=N; "
                                                  "the published grid is 256)")
    p.add_argument("--leg-angle", type=float, help="canonical hip spread, degrees (--set leg_angle_deg=X)")
    p.add_argument("--gradient-estimator", choices=ESTIMATORS,
                   help="surface gradients: lstsq (least squares) or fite (the published estimator)")
    stage_args.add_run_arguments(p, fresh="solve again even if an up-to-date field exists",
                      resume="keep an up-to-date field (the default: a field has no checkpoints)")


def run(args: argparse.Namespace) -> int:
    from fite.data.subject import Subject
    from fite.runtime import device_of
    from fite.skinning.build import run_skinning
    from fite.skinning.config import PRESETS

    shortcuts = {"resolution": args.resolution, "leg_angle_deg": args.leg_angle,
                 "gradient_estimator": args.gradient_estimator}
    args.set = [f"{k}={v}" for k, v in shortcuts.items() if v is not None] + list(args.set)
    resolved = stage_args.resolve_config(args, "skinning", PRESETS, command="skinning")
    if args.print_config:
        stage_args.print_config(resolved, "skinning")
        return 0
    cfg = resolved.cfg
    subject = Subject(args.subject)
    print(f"fite skinning: settings {resolved.source}")
    res = run_skinning(subject, cfg, device=device_of(args), seed=args.seed, fresh=args.fresh,
                       progress=not args.no_progress)
    if not res.solved:
        print(f"fite skinning: {res.path} is up to date for body {subject.body.hash}; skipped (--fresh redoes it)")
        return 0
    s = res.stats
    print(f"fite skinning: {res.path}: {cfg.resolution}^3 x {res.num_joints} joints, solve "
          f"{s.seconds:.1f} s (cpu {s.cpu_seconds:.1f} s), peak RSS {s.peak_rss_gb:.2f} GB, "
          f"surface error {s.surface_error_vertices:.5f} (vertices) "
          f"{s.surface_error_samples:.5f} (held-out samples), |dw/dn| ratio "
          f"{s.normal_derivative_ratio:.3f} (area-uniform; {s.normal_derivative_ratio_vertices:.3f} "
          f"per vertex), stored {res.size['bytes'] / 1e6:.1f} MB "
          f"({res.size['bricks']} fine bricks), total {res.seconds:.1f} s")
    print(f"fite skinning: slices {', '.join(str(p) for p in res.slices)}")
    return 0
