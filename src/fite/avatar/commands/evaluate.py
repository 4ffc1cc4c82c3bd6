"""paper-protocol metrics of trained runs: per-frame CSV, markdown table (each run vs the LBS-posed template), error renders

``--scans DIR --subject NAME`` measures a folder of new frame files of one outfit of the run (trained,
or fitted by ``fite fit``) with the same protocol, into ``metrics_scans-<DIR name>.*``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from fite.avatar.commands._common import add_run_settings_arguments
from fite.data.layout import SPLITS

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``fite evaluate`` (the common flags come from the CLI's common parser)."""
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN",
                   help="trained run folder(s) (runs/<name>); several runs of the same subjects are measured "
                        "on the same frames in one table, written as metrics_<split>_compare.* and "
                        "errors_<split>_compare.png so a run's own report stays")
    p.add_argument("--split", choices=SPLITS,
                   help="frames to evaluate (default test)")
    p.add_argument("--subject", metavar="NAME",
                   help="only this outfit of the run: a trained subject or one `fite fit` fitted; compared "
                        "runs then need only this subject (a one-outfit baseline beside a multi-outfit run)")
    p.add_argument("--scans", type=Path, metavar="DIR",
                   help="a folder of new frames (.npz: pose, transl, scan_pc, scan_n) of --subject, measured "
                        "instead of a split; the report is metrics_scans-<DIR name>.* beside the split's "
                        "(metrics_scans-<parent>-<DIR name>.* for a DIR named like a split)")
    p.add_argument("--frames", type=int, metavar="N",
                   help="at most N frames per subject, evenly spaced (default all)")
    p.add_argument("--poisson-depth", type=int, default=9,
                   help="Poisson octree depth of the evaluation meshes (default 9, the paper protocol)")
    p.add_argument("--samples", type=int, default=200_000,
                   help="surface samples per mesh (default 200000, the paper protocol)")
    p.add_argument("--out", type=Path, help="report folder (default <first run>/report)")
    p.add_argument("--minimal-body", action="store_true",
                   help="also measure the naked body posed by LBS (a table row of its own)")
    p.add_argument("--views", default="front", help="views of the error renders, e.g. front,side")
    p.add_argument("--threads", type=int, help="torch threads")
    p.add_argument("--no-cache", action="store_true",
                   help="measure every mesh again instead of reading the measurements of identical inputs "
                        "from <report>/measure_cache")
    p.add_argument("--workers", type=int, default=2,
                   help="processes that mesh and measure frames side by side (default 2)")
    from fite.avatar.config import INFERENCE_KEYS

    add_run_settings_arguments(p, INFERENCE_KEYS)


def run(args: argparse.Namespace) -> int:
    """Evaluate, print the markdown table, the ratios and the written paths; 0 on success."""
    from fite.avatar.commands._common import run_overrides
    from fite.avatar.evaluate import evaluate_runs
    from fite.avatar.run import RunFolder
    from fite.runtime import device_of

    if args.threads:
        from fite import runtime

        runtime.set_threads(args.threads)
    from fite.errors import ConfigError

    overrides = run_overrides(args)
    if args.print_config:
        return _print_configs(args.runs, overrides)
    if args.scans is not None and args.split is not None:
        raise ConfigError(f"--split {args.split} and --scans {args.scans}: give one source of frames")
    if args.scans is not None and args.subject is None:
        raise ConfigError(f"--scans {args.scans}: give the outfit the scans are of (--subject NAME)")
    t0 = time.perf_counter()
    first = RunFolder(args.runs[0])  # the report goes there, so only that run is held
    with first.holding(args.out if args.out is not None else first.report):
        res = evaluate_runs(args.runs, split=args.split or "test", max_frames=args.frames,
                            poisson_depth=args.poisson_depth, num_samples=args.samples, out_dir=args.out,
                            seed=args.seed, views=[v for v in args.views.split(",") if v.strip()],
                            minimal_body=args.minimal_body, progress=not args.no_progress,
                            overrides=overrides, workers=args.workers, subject=args.subject,
                            scans=args.scans, cache=not args.no_cache, device=device_of(args))
    n = sum(len(s.frames) for s in res.subjects)
    skipped = f", {res.skipped} skipped (Poisson mesh failed)" if res.skipped else ""
    lines = [res.table]
    for num, den in res.comparisons:
        ratios = ", ".join(f"{s.name} {q:.2f}×" for s, q in zip(res.subjects, res.ratios(num, den), strict=True))
        lines.append(f"{num.short} / {den.short} Chamfer on {res.split}: {ratios}")
    where = f"split {res.split}" if args.scans is None else f"the scans in {args.scans}"
    lines.append(f"fite evaluate: {n} frame(s) of {len(res.subjects)} subject(s) on {where} in "
                 f"{time.perf_counter() - t0:.1f} s{skipped}")
    lines += [f"  wrote {path}" for path in res.paths.values()]
    # A command prints its result, as fite.*.commands do (pyproject allows print only there by name).
    print("\n".join(lines))  # noqa: T201
    return 0


def _print_configs(runs: list[Path], overrides: list[str]) -> int:
    """``--print-config``: the run's settings; of several runs, one YAML document per run."""
    from fite.avatar.commands._common import print_run_config
    from fite.avatar.run import run_config
    from fite.template.implicit_runs import run_method

    for path in runs:
        if len(runs) > 1:
            print(f"--- # {path}")  # noqa: T201
        if run_method(path) is not None:  # an implicit baseline's run: its file as written
            print((Path(path) / "config.yaml").read_text(encoding="utf-8"), end="")  # noqa: T201
            continue
        print_run_config(*run_config(path, overrides=overrides))
    return 0
