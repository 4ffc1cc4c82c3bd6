"""pose sequences: retarget a BVH file or make a procedural motion

``fite motion``: retarget a BVH file or make a procedural motion for a body, save a MotionSequence npz.

    fite motion FILE.bvh [--body data/a/body.npz] --out m.npz [--fps 30] [--unit 0.05644] [--frames 0:600:1]
    fite motion --procedural walk [--seconds 4] [--fps 30] [--body ...] --out m.npz
    fite motion "walk+range-of-motion:22.5+FILE.bvh" [--seconds 4] [--body ...] --out m.npz
    fite motion --list

Parts joined by ``+`` play one after another with half a second of blended poses between them; a
procedural part takes ``--seconds`` or its own ``NAME:SECONDS``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fite.errors import ConfigError, DataError
from fite.motion.units import CMU_UNIT


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bvh", nargs="?", type=Path,
                        help="a BVH file (CMU MotionBuilder or 3ds Max naming), or parts joined by '+' "
                             "(BVH files, motion .npz files, procedural NAME or NAME:SECONDS)")
    parser.add_argument("--procedural", metavar="NAME", help="a procedural motion instead (see --list)")
    parser.add_argument("--list", action="store_true", help="list the procedural motions and exit")
    parser.add_argument("--body", type=Path, help="body.npz to pose (default: the embedded Anny body)")
    parser.add_argument("--out", type=Path, help="output motion .npz")
    parser.add_argument("--fps", type=float, default=30.0, help="output frame rate (default 30)")
    parser.add_argument("--seconds", type=float, default=4.0, help="procedural duration (default 4)")
    parser.add_argument("--unit", type=float, default=CMU_UNIT,
                        help=f"metres per BVH unit (default {CMU_UNIT}, CMU)")
    parser.add_argument("--frames", metavar="START:STOP:STEP",
                        help="BVH frames to use, as a Python slice of the file's frames")
    parser.add_argument("--align-floor", action="store_true",
                        help="shift the BVH root path so the body's feet touch down as the BVH's do")
    parser.add_argument("--variant", default="auto", help="BVH naming: auto|motionbuilder|3dsmax")


def parse_frames(text: str) -> slice:
    """``"START:STOP:STEP"`` (parts optional) -> slice; ConfigError on anything else."""
    parts = text.split(":")
    try:
        if len(parts) > 3:
            raise ValueError(text)
        vals = [int(p) if p.strip() else None for p in parts] + [None] * (3 - len(parts))
    except ValueError:
        raise ConfigError(f"--frames {text!r}: expected START:STOP:STEP with integers") from None
    if vals[2] is not None and vals[2] <= 0:
        raise ConfigError(f"--frames {text!r}: STEP must be a positive integer")
    return slice(*vals)


def _load_body(path: Path | None):
    from fite.body.skinned_body import SkinnedBody

    if path is None:
        from fite.body.anny import default_body  # lazily: building Anny is slow

        return default_body()
    if not path.is_file():
        raise DataError(f"{path}: body file not found; expected a body.npz (see `fite body`)")
    return SkinnedBody.load(path)


def _summary(seq, out: Path, source: str) -> str:
    T = seq.num_frames
    duration = (T - 1) / seq.fps if T > 1 else 0.0
    return (
        f"motion   {seq.name}  ({source})\n"
        f"frames   {T} @ {seq.fps:g} fps, {duration:.2f} s\n"
        f"joints   {len(seq.joint_names)}\n"
        f"body     {seq.body_hash}\n"
        f"saved    {out}\n"
    )


def run(args: argparse.Namespace) -> int:
    from fite.motion.procedural import list_procedural, procedural_motion
    from fite.motion.resolve import motion_parts, resolve_motion

    if args.list:
        motions = list_procedural()
        width = max(map(len, motions))
        sys.stdout.write("".join(f"{n:<{width}}  {d}\n" for n, d in motions.items()))
        return 0
    if (args.bvh is None) == (args.procedural is None):
        raise ConfigError("fite motion: give either a BVH file or --procedural NAME (see --list)")
    if args.out is None:
        raise ConfigError("fite motion: --out FILE.npz is required")
    if not (args.fps > 0):
        raise ConfigError(f"--fps {args.fps}: expected a positive number")
    parts = motion_parts(str(args.bvh)) if args.bvh is not None else []
    if len(parts) > 1:
        if args.frames or args.align_floor or args.variant != "auto" or args.unit != CMU_UNIT:
            raise ConfigError(f"fite motion {args.bvh}: --frames, --align-floor, --variant and --unit apply "
                              "to a single BVH file, not to a motion of several parts")
        seq = resolve_motion(str(args.bvh), _load_body(args.body), fps=args.fps, seconds=args.seconds)
        source = f"{len(parts)} parts"
    elif args.procedural is not None:
        if args.procedural not in list_procedural():
            raise ConfigError(f"procedural motion {args.procedural!r} is unknown; expected one of "
                              f"{', '.join(list_procedural())}")
        body = _load_body(args.body)
        seq = procedural_motion(args.procedural, body, seconds=args.seconds, fps=args.fps)
        source = f"procedural, {args.seconds:g} s"
    else:
        from fite.motion.bvh import read_bvh
        from fite.motion.retarget import retarget_bvh

        if not args.bvh.is_file():
            raise DataError(f"{args.bvh}: BVH file not found")
        bvh = read_bvh(args.bvh)
        if args.frames:
            bvh = bvh.select(parse_frames(args.frames))
        body = _load_body(args.body)
        seq = retarget_bvh(bvh, body, fps=args.fps, unit=args.unit, variant=args.variant,
                           align_floor=args.align_floor)
        source = f"{args.bvh}, {bvh.num_frames} frames @ {bvh.fps:g} fps"
    seq.validate(where=str(args.out))
    seq.save(args.out)
    sys.stdout.write(_summary(seq, args.out, source))
    return 0
