"""validate a dataset folder: one line per problem, exit 2 if any

`fite check data/<subject>`: a one-screen summary and every problem; exit 2 when there are any.
"""

from __future__ import annotations

import argparse

from fite.data.layout import USES


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("subject", help="subject folder data/<subject> (body.npz, train/, test/)")
    p.add_argument(
        "--needs",
        choices=USES,
        default="all",
        help="what the data must support (default all: stages 1 and 2 on train, poses on test)",
    )
    p.add_argument(
        "--resample-points",
        type=int,
        metavar="N",
        help="first rewrite scan_pc/scan_n of every frame with N points sampled on its scan mesh",
    )


def run(args: argparse.Namespace) -> int:
    from fite.data.check import check_subject
    from fite.data.resample import resample_points

    if args.resample_points is not None:
        n = resample_points(
            args.subject, args.resample_points, seed=args.seed, progress=not args.no_progress
        )
        print(f"resampled {n} frames to {args.resample_points} points")
    report = check_subject(args.subject, needs=args.needs)
    for line in report.summary_lines():
        print(line)
    for problem in report.problems:
        print(f"  - {problem}")
    return 0 if report.ok else 2
