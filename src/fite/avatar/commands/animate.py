"""stage 2: posed point clouds (PLY per frame or one NPZ, GIF, optional meshes) of a trained avatar for a motion"""

from __future__ import annotations

import argparse
from pathlib import Path

from fite.avatar.commands._common import add_run_settings_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fite.avatar.config import INFERENCE_KEYS

    p.add_argument("run", type=Path, help="trained run folder (runs/<name>)")
    p.add_argument("--subject", required=True, help="a trained subject's name, or a fitted one")
    p.add_argument("--motion", metavar="FILE|NAME",
                   help="X.bvh (retargeted), X.npz motion or a procedural motion name; default: the test split")
    p.add_argument("--out", type=Path, help="output folder (default runs/<name>/outputs/animate-<subject>)")
    p.add_argument("--frames", type=int, help="N frames spread over the motion (default all)")
    p.add_argument("--format", default="ply", metavar="ply|npz",
                   help="point clouds as a PLY with normals per frame (ply, the default), one animation.npz "
                        "of the whole sequence (npz), or both (ply,npz)")
    p.add_argument("--meshes", nargs="?", const="ply", default=None, metavar="ply|obj|glb",
                   help="also write a screened-Poisson mesh per frame, frame-00000_poisson.<ext>, in this "
                        "format (--meshes alone: ply; several: obj,glb)")
    p.add_argument("--no-gif", action="store_true", help="skip animation.gif")
    add_run_settings_arguments(p, INFERENCE_KEYS)


def run(args: argparse.Namespace) -> int:
    import time

    from fite.api import Run
    from fite.avatar.animate import POINT_FORMATS, parse_formats, parse_mesh_formats
    from fite.avatar.commands._common import print_run_config, run_overrides
    from fite.avatar.run import RunFolder, run_config
    from fite.runtime import device_of

    formats = parse_formats(args.format, POINT_FORMATS, flag="--format")  # a typo costs no loading
    mesh_formats = parse_mesh_formats(args.meshes)
    if args.print_config:
        return print_run_config(*run_config(RunFolder(args.run).root, overrides=run_overrides(args)))
    run = Run(args.run, settings=run_overrides(args), device=device_of(args))
    out = args.out or run.folder.animation_dir(args.subject)
    t0 = time.perf_counter()
    files = run.export(args.subject, out, motion=args.motion, frames=args.frames, formats=formats,
                       meshes=mesh_formats, gif=not args.no_gif, progress=not args.no_progress)
    print(f"fite animate: {files.num_frames} frames of {args.subject} ({', '.join(formats)}"
          f"{', meshes ' + ','.join(mesh_formats) if mesh_formats else ''}) in {time.perf_counter() - t0:.1f} s "
          f"-> {out}")
    return 0
