"""Body fitting on synthetic scans whose true body is known: joint, shape and residual errors per outfit.

Each outfit's frames (``fite synth`` output) lose their pose files, the scans are turned about the up
axis and moved at random (one placement for the sequence, as a scanner's frame; ``--placement frame``:
one per frame), and ``fit_body`` fits a shape and the poses from the scan points alone. The
errors are against the true posed joints (turned and moved the same way) and the true rest body:

    python benchmarks/eval_body_fit.py DATA/tights DATA/long-dress [--frames 8] [--shape fixed|anny]
        [--outliers 0.01] [--hole-cm 10] [--mm] [--placement sequence|frame] [--json out.json]
    python benchmarks/eval_body_fit.py DATA/tights --fitted FITTED/tights    # an import's fitted poses

``--shape anny`` fits the anny phenotype from a different start (gender neutral, other values 0.5);
``fixed`` keeps the true body and fits poses only. ``--outliers`` adds that share of random points in the
scan's bounding box, ``--hole-cm`` cuts a hole of that diameter at a random scan point, ``--mm`` writes the
scans in millimetres (the unit detection must undo it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from fite.body import axis_angle_to_matrix
from fite.body.shape_space import AnnyShapeSpace, LinearShapeSpace
from fite.data import Subject
from fite.data.frame import read_frame
from fite.data.importers.body_fit import BodyFitSettings, fit_body
from fite.data.importers.raw_scans import RawScan, detect_frame, to_fit_scan


def corrupted_scans(subject: Subject, frames: int, rng, *, outliers: float, hole_cm: float, mm: bool,
                    per_frame: bool = False):
    """(FitScan list in metres after unit detection, per-frame (R, t), true poses, true transl)."""
    paths = subject.frame_paths("train")
    paths = [paths[i] for i in np.linspace(0, len(paths) - 1, min(frames, len(paths))).round().astype(int)]
    scans, moves, poses, transl = [], [], [], []
    for p in paths:
        fr = read_frame(p)
        x, n = fr.scan_pc.astype(np.float64), fr.scan_n.astype(np.float64)
        if hole_cm > 0:
            c = x[rng.integers(len(x))]
            keep = np.linalg.norm(x - c, axis=1) > hole_cm / 200.0
            x, n = x[keep], n[keep]
        if outliers > 0:
            k = int(outliers * len(x))
            lo, hi = x.min(0), x.max(0)
            xo = rng.uniform(lo, hi, (k, 3))
            no = rng.normal(size=(k, 3))
            x, n = np.concatenate([x, xo]), np.concatenate([n, no / np.linalg.norm(no, axis=1, keepdims=True)])
        if per_frame or not moves:  # one placement for the whole sequence unless per_frame
            yaw = rng.uniform(0, 2 * math.pi)
            R = axis_angle_to_matrix(torch.tensor([0.0, yaw, 0.0], dtype=torch.float64)).numpy()
            t = rng.uniform(-1, 1, 3)
        scans.append((p.stem, x @ R.T + t, n @ R.T))
        moves.append((R, t))
        poses.append(fr.pose)
        transl.append(fr.transl)
    scale = 1000.0 if mm else 1.0
    raws = [RawScan(name, Path(name), scale * x, None, n) for name, x, n in scans]
    Rf, s, info = detect_frame(raws)
    fit_scans = [to_fit_scan(r, Rf, s, rng=rng) for r in raws]  # as `fite import scans` prepares them
    return fit_scans, moves, np.stack(poses), np.stack(transl), info


def joint_errors(J_true: np.ndarray, J_fit: np.ndarray, names) -> dict:
    """The error summary of (F, J, 3) posed joints: mean and p95 over all frame-joints, worst frame's mean (cm)."""
    err = 100 * np.linalg.norm(J_true - J_fit, axis=-1)  # (F, J) cm
    return {"joint_mean_cm": float(err.mean()), "joint_p95_cm": float(np.percentile(err, 95)),
            "worst_frame_cm": float(err.mean(1).max()),
            "worst_joints": {names[j]: round(float(err[:, j].mean()), 1) for j in np.argsort(-err.mean(0))[:4]}}


def compare_fitted(true_root: Path, fitted_root: Path) -> list[dict]:
    """Per split, a fitted subject's posed joints (``fite import scans --fit-body`` output) against the
    true subject's frames of the same names."""
    true, fitted = Subject(true_root), Subject(fitted_root)
    shape_cm = 100 * float(np.linalg.norm(fitted.body.vertices.numpy() - true.body.vertices.numpy(), axis=1).mean())
    rows = []
    for split in ("train", "test"):
        pairs = [(p, fitted_root / split / p.name) for p in true.frame_paths(split)
                 if (fitted_root / split / p.name).is_file()]
        if not pairs:
            continue
        a = [read_frame(p) for p, _ in pairs]
        b = [read_frame(q) for _, q in pairs]
        Ja = true.body.kinematics(torch.from_numpy(np.stack([f.pose for f in a])),
                                  torch.from_numpy(np.stack([f.transl for f in a]))).joints.numpy()
        Jb = fitted.body.kinematics(torch.from_numpy(np.stack([f.pose for f in b])),
                                    torch.from_numpy(np.stack([f.transl for f in b]))).joints.numpy()
        rows.append({"subject": fitted_root.name, "split": split, "frames": len(pairs), "shape_vertex_cm": shape_cm,
                     **joint_errors(Ja, Jb, true.body.joint_names)})
    return rows


def fit_settings(args) -> BodyFitSettings:
    """The defaults with --iterations and every --fit KEY=VALUE (numbers as the field's type)."""
    s = BodyFitSettings(iterations=args.iterations, w_turn=0.0 if args.placement == "frame" else BodyFitSettings.w_turn)
    changes = {}
    for item in args.fit:
        key, _, value = item.partition("=")
        changes[key] = type(getattr(s, key))(value) if getattr(s, key) is not None else float(value)
    return dataclasses.replace(s, **changes).validate()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("subjects", nargs="+", type=Path)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--shape", choices=("fixed", "anny"), default="anny")
    ap.add_argument("--outliers", type=float, default=0.0)
    ap.add_argument("--hole-cm", type=float, default=0.0)
    ap.add_argument("--mm", action="store_true")
    ap.add_argument("--placement", choices=("sequence", "frame"), default="sequence",
                    help="one random turn and shift for the whole sequence (a scanner's frame), or one per "
                         "frame (then the fit's w_turn is 0: the frames share no world frame)")
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--fit", action="append", default=[], metavar="KEY=VALUE",
                    help="a BodyFitSettings field, e.g. w_outside=20000 (repeatable)")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--fitted", nargs="+", type=Path, metavar="DIR",
                    help="instead of fitting: compare these fitted subject folders (one per subject, from "
                         "`fite import scans --fit-body`) with the subjects' true poses, frame by frame")
    args = ap.parse_args()
    torch.set_flush_denormal(True)
    rows = []
    if args.fitted:
        if len(args.fitted) != len(args.subjects):
            ap.error("--fitted needs one folder per subject")
        for true_root, fitted_root in zip(args.subjects, args.fitted, strict=True):
            for row in compare_fitted(true_root, fitted_root):
                rows.append(row)
                print(json.dumps(row))
        args.subjects = []
    for root in args.subjects:
        subj = Subject(root)
        body = subj.body
        rng = np.random.default_rng(0)
        scans, moves, poses, transl, info = corrupted_scans(subj, args.frames, rng, outliers=args.outliers,
                                                            hole_cm=args.hole_cm, mm=args.mm,
                                                            per_frame=args.placement == "frame")
        space = LinearShapeSpace.fixed(body) if args.shape == "fixed" else AnnyShapeSpace({"gender": 0.5})
        t0 = time.perf_counter()
        fit = fit_body(space, scans, fit_settings(args), progress=sys.stderr.isatty())
        seconds = time.perf_counter() - t0
        fitted = space.body(fit.shape)
        J_true = body.kinematics(torch.from_numpy(poses), torch.from_numpy(transl)).joints.numpy()
        J_true = np.stack([J_true[i] @ R.T + t for i, (R, t) in enumerate(moves)])
        J_fit = fitted.kinematics(fit.poses, fit.transl).joints.numpy()
        shape_cm = 100 * float(np.linalg.norm(fitted.vertices.numpy() - body.vertices.numpy(), axis=1).mean())
        row = {"subject": root.name, "frames": len(scans), **joint_errors(J_true, J_fit, body.joint_names),
               "shape_vertex_cm": shape_cm, "seconds_per_frame": seconds / len(scans),
               "scan_to_body_mm": float(fit.scan_to_body_mm.mean()), "outside_share": float(fit.outside_share.mean()),
               "units": info["units"]}
        if args.shape == "anny":
            row["phenotype"] = space.describe(fit.shape)["phenotype"]
        rows.append(row)
        print(json.dumps(row))
    if args.json:
        args.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
