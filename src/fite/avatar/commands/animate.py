"""stage 2: posed point clouds (PLY + GIF, optional meshes) of a trained avatar for a motion"""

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
    p.add_argument("--meshes", action="store_true", help="also write screened-Poisson meshes")
    p.add_argument("--no-gif", action="store_true", help="skip animation.gif")
    add_run_settings_arguments(p, INFERENCE_KEYS)


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from fite.avatar.animate import animate_sequence
    from fite.avatar.commands._common import print_run_config, run_overrides
    from fite.avatar.run import RunFolder, find_subject, load_run, run_config, test_motion
    from fite.motion import resolve_motion

    run_folder = RunFolder(args.run)
    if args.print_config:
        return print_run_config(*run_config(run_folder.root, overrides=run_overrides(args)))
    cfg, extra, model, feats, datas = load_run(run_folder.root, overrides=run_overrides(args))
    sd, g, subj = find_subject(run_folder, args.subject, extra, datas, feats, cfg, model)
    if args.motion is None:
        poses, transl, fps = test_motion(subj)
    else:
        seq = resolve_motion(args.motion, subj.body, fps=30.0)
        poses, transl, fps = seq.poses.float(), seq.transl.float(), seq.fps
    if args.frames:
        idx = np.linspace(0, len(poses) - 1, min(args.frames, len(poses))).round().astype(int)
        poses, transl = poses[idx], transl[idx]
    out = args.out or run_folder.animation_dir(args.subject)
    t0 = time.perf_counter()
    with run_folder.holding(out):
        paths = animate_sequence(model, g, sd, poses, transl, out, meshes=args.meshes,
                                 gif=not args.no_gif, fps=min(fps, 30.0), progress=not args.no_progress)
    print(f"fite animate: {len(paths)} frames of {args.subject} in {time.perf_counter() - t0:.1f} s -> {out}")
    return 0
