"""build a body.npz (embedded Anny phenotype, or SMPL-family files)

``fite body``: write a body.npz from the embedded Anny model (any phenotype) or from SMPL-family files.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

from fite.errors import BodyModelError, DataError

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from fite.body.phenotypes import PHENOTYPE_NAMES

    parser.add_argument("--out", required=True, type=Path, help="output body.npz")
    anny = parser.add_argument_group("embedded Anny body (default)")
    for name in PHENOTYPE_NAMES:
        default = {"gender": 1.0, "age": 2 / 3}.get(name, 0.5)
        extra = {"gender": " (0 male, 1 female)", "age": " (-1/3 newborn, 2/3 young adult, 1 old)"}.get(name, "")
        anny.add_argument(f"--{name}", type=float, default=default, metavar="X",
                          help=f"anny phenotype {name}{extra}; default {default:.4g}")
    anny.add_argument("--makehuman", action="store_true",
                      help="also write makehuman.npz (19158-vertex MakeHuman topology, same skeleton) and "
                           "anny_build.npz (body -> makehuman vertex map) beside --out")
    smpl = parser.add_argument_group("SMPL-family model files instead of Anny")
    smpl.add_argument("--smpl", type=Path, metavar="MODEL", help="SMPL/SMPL-X model .pkl or .npz")
    smpl.add_argument("--betas", default=None, metavar="B1,B2,...", help="comma-separated shape coefficients")
    smpl.add_argument("--tpose-mesh", type=Path, default=None, metavar="MESH",
                      help="subject's minimal T-pose mesh (.ply/.obj, or .npy vertices) replacing the template")


def _parse_betas(text: str | None) -> list[float] | None:
    if text is None:
        return None
    try:
        return [float(b) for b in text.split(",") if b.strip()]
    except ValueError as e:
        raise BodyModelError(f"--betas {text!r}: expected comma-separated numbers ({e})") from e


def _read_tpose_vertices(path: Path | None) -> np.ndarray | None:
    if path is None:
        return None
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    if path.suffix.lower() == ".npy":
        try:
            v = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise DataError(f"{path}: not a readable .npy array ({e})") from e
    else:
        import trimesh

        try:
            v = np.asarray(trimesh.load(path, process=False, force="mesh").vertices)
        except Exception as e:  # trimesh raises many kinds for bad files
            raise DataError(f"{path}: not a readable mesh ({type(e).__name__}: {e})") from e
    v = np.asarray(v, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise DataError(f"{path}: vertices have shape {v.shape}; expected (V, 3)")
    return v


def run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    out = Path(args.out)
    if args.smpl is not None:
        if args.makehuman:
            raise BodyModelError("--makehuman applies to the Anny body only; drop it or drop --smpl")
        from fite.body.smpl import load_smpl_body

        body = load_smpl_body(args.smpl, betas=_parse_betas(args.betas),
                              tpose_vertices=_read_tpose_vertices(args.tpose_mesh))
        body.save(out)
        written = [out]
    else:
        if args.betas is not None or args.tpose_mesh is not None:
            raise BodyModelError("--betas and --tpose-mesh need --smpl MODEL")
        from fite.body.anny import build_anny
        from fite.body.anny_rig import PHENOTYPE_NAMES

        build = build_anny(**{name: getattr(args, name) for name in PHENOTYPE_NAMES},
                           progress=not args.no_progress)
        body = build.body
        if args.makehuman:
            if out.name in ("makehuman.npz", "anny_build.npz"):
                raise BodyModelError(f"--out {out}: with --makehuman that name is taken; use e.g. body.npz")
            build.save(out.parent, body_file=out.name)
            written = [out, out.parent / "makehuman.npz", out.parent / "anny_build.npz"]
        else:
            body.save(out)
            written = [out]
    v = body.vertices
    height = float(v[:, 1].max() - v[:, 1].min())
    summary = (f"fite body: {', '.join(str(p) for p in written)}: {body.num_vertices} vertices, "
               f"{body.faces.shape[0]} faces, {body.num_joints} joints, height {height:.3f} m, "
               f"hash {body.hash}, {time.perf_counter() - t0:.1f} s")
    print(summary)  # the command's result line goes to stdout
    return 0
