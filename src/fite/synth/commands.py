"""synthetic clothed scans: Anny body + garments + motion -> a subject folder (train/test scans)

``fite synth``: generate a synthetic clothed-scan subject.

    fite synth --out data/<subject> [--outfit tights|skirt|long-dress|FILE.mhclo ...]
               [--motion FILE.bvh|motion.npz|PART+PART... | --procedural walk [--seconds S]] [--fps 30] [--frames N]
               [--split interpolation|extrapolation] [--every 2] [--test-motion ...]
               [--gender 1 --age 0.667 ...] [--poisson-depth 8] [--points 40000] [--body-surface full|visible]
               [--calibration [N]] [--physics [--substeps 10 --iterations 10 --fabric cotton]]
               [--workers 2] [--fresh]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from fite.errors import ConfigError, MeshError

PHENOTYPE_KEYS = ("gender", "age", "muscle", "weight", "height", "proportions", "cupsize", "firmness",
                  "african", "asian", "caucasian")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="subject folder to write (data/<subject>)")
    p.add_argument("--outfit", nargs="+", default=["tights"], metavar="NAME|FILE.mhclo",
                   help="tights, skirt, long-dress, or one or more MakeHuman .mhclo files (default tights)")
    m = p.add_mutually_exclusive_group()
    m.add_argument("--motion", metavar="FILE", help="a BVH file (retargeted), a motion .npz of this body, or "
                   "parts joined by '+' (files or procedural NAME[:SECONDS]) played in order")
    m.add_argument("--procedural", metavar="NAME", help="a procedural motion (default walk; `fite motion --list`)")
    p.add_argument("--seconds", type=float, default=4.0, help="procedural motion length (default 4)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate the motion is resampled to (default 30)")
    p.add_argument("--frames", type=int, metavar="N", help="N frames spread evenly over the motion (default all)")
    p.add_argument("--split", choices=("interpolation", "extrapolation"), default="interpolation",
                   help="interpolation: every k-th frame trains, the rest test; extrapolation: test on "
                        "--test-motion")
    p.add_argument("--every", type=int, default=2, help="k of the interpolation split (default 2)")
    p.add_argument("--test-motion", metavar="FILE|NAME", help="BVH, motion .npz or procedural name to test on (extrapolation: the test split; "
                   "interpolation: an extra extrapolation/ split)")
    p.add_argument("--test-frames", type=int, metavar="N", help="test frames of --test-motion (default --frames)")
    p.add_argument("--test-keep", type=int, metavar="N",
                   help="scan only N frames of each test set, evenly spaced, ends kept (default all)")
    p.add_argument("--calibration", type=int, nargs="?", const=1, default=0, metavar="N",
                   help="add N training frames (default 1) held in the a-pose calibration pose (arms 45° "
                        "down, legs as in the canonical pose), as a scan session opens with")
    for key in PHENOTYPE_KEYS:
        p.add_argument(f"--{key}", type=float, help=f"Anny phenotype {key} (default: the adult default)")
    p.add_argument("--poisson-depth", type=int, default=8, help="screened Poisson octree depth (default 8)")
    p.add_argument("--points", type=int, default=40000, help="points sampled per scan (default 40000)")
    p.add_argument("--views", type=int, default=32, help="scanner view directions (default 32)")
    p.add_argument("--pixel-mm", type=float, default=4.0, help="scanner pixel size in mm (default 4)")
    p.add_argument("--body-surface", choices=("full", "visible"), default="full",
                   help="skin the scanner sees: full (skin inside the clothes is dropped, skin pushed out "
                        "through them stays) or visible (rest-pose hidden faces removed)")
    ph = p.add_argument_group("physics", "simulate the loose garments with newton's VBD cloth solver "
                                          "(pip install fite[physics])")
    ph.add_argument("--physics", action="store_true",
                    help="simulate the garments through the motion instead of deforming them procedurally "
                         "(experimental: fast knee raises still pass through the cloth; docs/physics.md)")
    ph.add_argument("--substeps", type=int, default=10, help="solver steps per frame (default 10)")
    ph.add_argument("--iterations", type=int, default=10, help="VBD iterations per substep (default 10)")
    ph.add_argument("--fabric", default="cotton", help="cloth material: cotton (default), silk, denim, jersey")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--fresh", action="store_true", help="delete the frames an earlier run wrote first")
    g.add_argument("--resume", action="store_true",
                   help="keep the frames an earlier run wrote with the same settings; scan the rest (the default)")


def run(args: argparse.Namespace) -> int:
    from fite.synth.generate import generate_subject
    from fite.synth.scanner import ScannerSettings

    if not 4 <= args.poisson_depth <= 12:
        raise ConfigError(f"--poisson-depth {args.poisson_depth}: expected an integer in 4..12")
    if args.split == "extrapolation" and not args.test_motion:
        raise ConfigError("--split extrapolation needs --test-motion FILE|NAME")
    outfit = ",".join(args.outfit)
    if len(args.outfit) > 1 and not all(o.endswith(".mhclo") for o in args.outfit):
        raise ConfigError(f"--outfit {' '.join(args.outfit)}: several garments must all be .mhclo files")
    for o in args.outfit:
        if o.endswith(".mhclo") and not Path(o).is_file():
            raise ConfigError(f"--outfit {o}: file not found")
    phenotype = {k: getattr(args, k) for k in PHENOTYPE_KEYS if getattr(args, k) is not None}
    scanner = ScannerSettings(
        num_views=args.views, pixel_m=args.pixel_mm / 1e3, num_points=args.points,
        poisson=dataclasses.replace(ScannerSettings().poisson, depth=args.poisson_depth),
    )
    physics = None
    if args.physics:
        from fite.synth.physics import PhysicsSettings, require_engine

        require_engine()
        physics = PhysicsSettings(substeps=args.substeps, iterations=args.iterations, fabric=args.fabric).validate()
    report = generate_subject(
        args.out, phenotype=phenotype, outfit_spec=outfit, motion=args.motion or args.procedural or "walk",
        split=args.split, every=args.every, test_motion=args.test_motion, frames=args.frames,
        test_frames=args.test_frames, test_keep=args.test_keep, fps=args.fps, seconds=args.seconds, scanner=scanner,
        calibration=args.calibration, seed=args.seed,
        workers=args.workers, body_surface=args.body_surface, physics=physics, fresh=args.fresh, progress=not args.no_progress,
    )
    for line in report.summary_lines():
        print(line)
    if report.failed:
        raise MeshError(f"{args.out}: {len(report.failed)} frame(s) could not be closed by Poisson "
                        f"({', '.join(report.failed)}); the others are written")
    return 0
