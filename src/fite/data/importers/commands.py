"""bring CAPE, ReSynth or plain scan folders into data/<subject>

``fite import {scans,cape,resynth}``: bring real data into ``data/<subject>/`` (the subject folder layout).

    fite import scans SRC --body body.npz --out data/<subject> [--close]
    fite import scans SRC --fit-body [--body anny|SMPL.pkl|body.npz] [--gender female] [--height 1.7] --out data/<subject>
    fite import cape CAPE_ROOT --subject 00096 --outfit longshort --smpl-model SMPL_MALE.pkl --out data/00096_longshort
    fite import resynth SRC_DIR --smplx-model SMPLX_FEMALE.npz [--params DIR] --out data/<subject>
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fite.errors import ConfigError, DataError

DESCRIPTION = """\
Write a subject folder: body.npz, train/ and test/ frame npz files (pose, transl, closed scan mesh
scan_v/scan_f, --num-points surface points scan_pc/scan_n) and subject.json (source, split, settings,
per-frame checks). Importers:

  scans    a folder of posed meshes <stem>.ply|.obj, each with <stem>.npz or <stem>.json holding
           'pose' (J,3) or (J*3,) and 'transl' (3,), plus the subject's body.npz (`fite body`);
           or, with --fit-body, raw scans alone (meshes or point clouds, any placement, metres or
           millimetres): fite fits the body's shape and a pose per scan itself.
  cape     the CAPE dataset's raw release (from the CAPE dataset download page, registration
           needed): its sequences/ and minimal_body_shape/ folders, plus an SMPL model file
           (SMPL_MALE/SMPL_FEMALE .pkl or .npz from the official SMPL download page).
  resynth  POP's packed ReSynth frames (scan_pc, scan_n, body_verts, scan_name; from the POP /
           ReSynth download page), plus an SMPL-X model file (SMPLX_FEMALE/MALE/NEUTRAL .npz or .pkl
           from the official SMPL-X download page), and optionally the
           released per-frame SMPL-X parameter files (--params); without them the poses are fitted.

No model file ships with fite: the licences of SMPL, SMPL-X and CAPE require each user to download
them. Splits: everything goes to train unless --test-every K or --split is given (resynth keeps the
source's train/ and test/ folders by default)."""


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=Path, help="output subject folder data/<subject>")
    p.add_argument("--num-points", type=int, default=40000,
                   help="scan_pc/scan_n points per frame, the same for every frame (default 40000, as POP)")
    p.add_argument("--frames", metavar="N|START:STOP:STEP",
                   help="import only these of the sorted source frames (N: the first N)")
    p.add_argument("--split", metavar="SPEC",
                   help="train | source | a test fraction such as 0.2 (the last 20%% of the sorted "
                        "frames go to test) | test=NAMES[;train=NAMES] with NAMES = a,b,... (names or "
                        "glob patterns) or @FILE (one per line)")
    p.add_argument("--test-every", type=int, metavar="K",
                   help="frame i (0-based, after --frames) goes to test when (i+1) %% K == 0")
    p.add_argument("--poisson-depth", type=int, default=9,
                   help="octree depth of the screened Poisson meshes (default 9)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="keep frames an earlier run wrote; import the rest")
    g.add_argument("--fresh", "--overwrite", dest="fresh", action="store_true",
                   help="delete the frames an earlier import wrote first")
    # The common flags, also accepted after the importer name (argparse reads the parent's only before it).
    p.add_argument("--seed", type=int, default=argparse.SUPPRESS, help="sampling seed (default 0)")
    p.add_argument("--no-progress", action="store_true", default=argparse.SUPPRESS,
                   help="hide progress bars")
    p.add_argument("--device", default=argparse.SUPPRESS, help="auto|cpu|cuda[:i] (default auto)")
    p.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="log debug messages")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = DESCRIPTION
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    sub = parser.add_subparsers(dest="importer", metavar="IMPORTER", required=True)

    p = sub.add_parser("scans", help="a folder of posed .ply/.obj meshes + pose files",
                       description="Import <stem>.ply|.obj meshes (world space, metres) with <stem>.npz or "
                                   "<stem>.json pose files ('pose' (J,3)/(J*3,) relative to the body's rest "
                                   "pose, 'transl' (3,)): scan = LBS(body, pose) + transl. J must be the "
                                   "body's joint count. Needs the subject's body.npz (`fite body`).")
    p.add_argument("src", type=Path, help="folder of meshes and pose files (with --fit-body: scans alone)")
    p.add_argument("--body", help="the subject's body.npz (any SkinnedBody); with --fit-body also 'anny' (the "
                                  "default: its shape is fitted) or an SMPL-family model file (its betas are fitted)")
    p.add_argument("--close", action="store_true",
                   help="close open meshes by screened Poisson (else an open mesh is an error)")
    g = p.add_argument_group("body fitting (--fit-body)")
    g.add_argument("--fit-body", action="store_true",
                   help="fit one body shape and a pose + translation per scan (no pose files needed)")
    g.add_argument("--gender", help="anny: female, male, neutral or a value in [0, 1] (default: fitted, from neutral)")
    g.add_argument("--height", type=float, metavar="M", help="the subject's height in metres, when known")
    g.add_argument("--up", choices=("y", "z"), help="the scans' up axis (default: detected)")
    g.add_argument("--units", choices=("m", "mm"), help="the scans' units (default: detected)")
    g.add_argument("--unordered", action="store_true",
                   help="the scans are not a sequence in one scanner frame (no smoothness of the pose, "
                        "no cost for the body turning, between consecutive frames)")
    g.add_argument("--fit-iterations", type=int, default=300, help="joint shape + pose steps (default 300)")
    _common(p)

    p = sub.add_parser("cape", help="the CAPE raw release (SMPL registrations)",
                       description="Import one CAPE subject + outfit from CAPE_ROOT/sequences/<subject>/"
                                   "<outfit>_<motion>/*.npz (v_posed, pose, transl) and CAPE_ROOT/"
                                   "minimal_body_shape/<subject>/<subject>_minimal.npy. Needs the SMPL model "
                                   "file of the subject's gender (SMPL_MALE.pkl/.npz or SMPL_FEMALE, from the "
                                   "official SMPL download page; CAPE is on the CAPE dataset page).")
    p.add_argument("root", type=Path, help="CAPE_ROOT (holds sequences/ and minimal_body_shape/)")
    p.add_argument("--subject", required=True, help="CAPE subject id, e.g. 00096")
    p.add_argument("--outfit", required=True, help="outfit, e.g. longshort (sequences <outfit>_*)")
    p.add_argument("--motions", metavar="GLOBS", help="comma-separated globs on motion names, e.g. 'ATU*,hips'")
    p.add_argument("--smpl-model", required=True, type=Path, help="SMPL model file (.pkl or .npz)")
    p.add_argument("--gender", choices=("female", "male", "neutral"),
                   help="the subject's gender (default: from the model file name)")
    p.add_argument("--close", action="store_true", help="close open meshes by Poisson (SMPL's mesh is closed)")
    _common(p)

    p = sub.add_parser("resynth", help="POP's packed ReSynth frames (SMPL-X)",
                       description="Import POP-packed ReSynth npz frames (scan_pc, scan_n, body_verts, "
                                   "scan_name) from SRC_DIR or its train/, val/ (as train) and test/ folders. "
                                   "The points are closed by screened Poisson. Needs the SMPL-X model file "
                                   "(SMPLX_FEMALE.npz etc., official SMPL-X download page). Poses come from "
                                   "--params (per-frame npz/pkl named by scan_name with global_orient, "
                                   "body_pose, transl, betas) or are fitted to body_verts: shared betas + "
                                   "per-frame pose and transl, vertex to vertex. fite bodies are pure LBS, so "
                                   "SMPL-X pose blend shapes remain in the reported error.")
    p.add_argument("src", type=Path, help="folder of packed npz frames")
    p.add_argument("--smplx-model", required=True, type=Path, help="SMPL-X model file (.npz or .pkl)")
    p.add_argument("--params", type=Path, metavar="DIR", help="released SMPL-X parameter files")
    p.add_argument("--fit-joints", choices=("all", "body"), default="all",
                   help="fit all 55 joints (default) or only pelvis..wrists, keeping jaw, eyes and fingers at 0")
    p.add_argument("--num-betas", type=int, default=10, help="shape coefficients fitted (default 10)")
    p.add_argument("--fit-iterations", type=int, default=50,
                   help="Levenberg-Marquardt steps per batch at most (default 50)")
    _common(p)


def _settings(args):
    from fite.data.importers._layout import ImportSettings

    if args.num_points <= 0:
        raise ConfigError(f"--num-points {args.num_points}: expected a positive integer")
    if not 1 <= args.poisson_depth <= 14:
        raise ConfigError(f"--poisson-depth {args.poisson_depth}: expected 1..14")
    return ImportSettings(num_points=args.num_points, seed=getattr(args, "seed", 0),
                          close=getattr(args, "close", False), poisson_depth=args.poisson_depth,
                          resume=args.resume, overwrite=args.fresh)


GENDERS = {"female": 1.0, "male": 0.0, "neutral": 0.5}


def _shape_space(args):
    """The shape space --fit-body fits and its label: anny (phenotype), an SMPL model (betas) or a
    fixed body.npz (poses only)."""
    from fite.body.shape_space import ANNY_FITTED, AnnyShapeSpace, LinearShapeSpace

    spec = args.body or "anny"
    if spec == "anny":
        phenotype, fitted = {}, list(ANNY_FITTED)
        if args.gender is not None:
            try:
                value = GENDERS[args.gender] if args.gender in GENDERS else float(args.gender)
            except ValueError:
                raise ConfigError(f"--gender {args.gender}: expected female, male, neutral or a number in [0, 1]") from None
            if not 0.0 <= value <= 1.0:
                raise ConfigError(f"--gender {args.gender}: expected a number in [0, 1]")
            phenotype["gender"] = value
            fitted.remove("gender")
        else:
            phenotype["gender"] = 0.5  # fitted from neutral, where the gradient is largest
        return AnnyShapeSpace(phenotype, fitted), "anny"
    path = Path(spec)
    if not path.is_file():
        raise DataError(f"--body {spec}: not found; expected anny, an SMPL-family model file or a body.npz")
    if args.gender is not None:
        raise ConfigError("--gender applies to --body anny; an SMPL model file has its gender, a body.npz its shape")
    from fite.body import SkinnedBody, read_smpl_model

    if path.suffix.lower() == ".npz" and "shapedirs" not in _npz_keys(path):
        return LinearShapeSpace.fixed(SkinnedBody.load(path)), str(path)
    return LinearShapeSpace.from_smpl(read_smpl_model(path)), str(path)


def _npz_keys(path: Path) -> list[str]:
    """The array names of an npz file, read without loading (or unpickling) any of them."""
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as z:
            return list(z.files)
    except (OSError, ValueError) as e:
        raise DataError(f"{path}: not a readable npz file ({e})") from e


def run(args: argparse.Namespace) -> int:
    from fite.data.importers import _layout
    from fite.data.importers.fit import FitSettings

    settings = _settings(args)
    frames = _layout.parse_frames(args.frames)
    progress = not getattr(args, "no_progress", False)
    kw = {"frames": frames, "settings": settings, "progress": progress}
    if args.importer == "scans" and args.fit_body:
        from fite.data.importers.body_fit import BodyFitSettings
        from fite.data.importers.raw_scans import SHEET_FILE, import_raw_scans

        space, label = _shape_space(args)
        fit = BodyFitSettings(ordered=not args.unordered, iterations=args.fit_iterations, height_m=args.height,
                              seed=getattr(args, "seed", 0)).validate()
        result, fitted = import_raw_scans(args.src, space, args.out, fit=fit, up=args.up, units=args.units,
                                          body_source=label,
                                          split=_layout.parse_split(args.split, test_every=args.test_every), **kw)
        what = (f"scans from {args.src}, body fitted ({label}; scan → body {fitted.scan_to_body_mm.mean():.1f} mm, "
                f"body → scan {fitted.body_to_scan_mm.mean():.1f} mm mean; fitted in {fitted.seconds:.0f} s, "
                f"{fitted.seconds / len(fitted.poses):.1f} s per frame; {args.out / SHEET_FILE})")
    elif args.importer == "scans":
        from fite.body import SkinnedBody
        from fite.data.importers.scans import import_scans

        if args.body is None:
            raise ConfigError("fite import scans: --body body.npz is needed (or --fit-body to fit one)")
        body = Path(args.body)
        if not body.is_file():
            raise DataError(f"{body}: body file not found; expected a body.npz (see `fite body`)")
        result = import_scans(args.src, SkinnedBody.load(body), args.out, body_path=str(body),
                              split=_layout.parse_split(args.split, test_every=args.test_every), **kw)
        what = f"scans from {args.src}"
    elif args.importer == "cape":
        from fite.data.importers.cape import import_cape

        result = import_cape(args.root, args.subject, args.outfit, args.smpl_model, args.out,
                             motions=args.motions, gender=args.gender,
                             split=_layout.parse_split(args.split, test_every=args.test_every), **kw)
        what = f"CAPE {args.subject} {args.outfit} from {args.root}"
    else:
        from fite.data.importers.resynth import import_resynth

        fit = FitSettings(joints=args.fit_joints, num_betas=args.num_betas,
                          iterations=args.fit_iterations)
        split = _layout.parse_split(args.split or ("source" if args.test_every is None else None),
                                    test_every=args.test_every)
        result = import_resynth(args.src, args.smplx_model, args.out, params_dir=args.params, fit=fit,
                                split=split, **kw)
        what = f"ReSynth from {args.src}"
    sys.stdout.write("\n".join(_layout.summary_lines(result, what)) + "\n")
    return 0
