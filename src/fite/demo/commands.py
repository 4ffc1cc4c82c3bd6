"""the embedded default end to end: Anny body, 3 synthetic outfits, stages 0-2, evaluation, report

``fite demo [--preset demo] [--out runs/demo] [--fresh]``: argparse entry points.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fite._util import stage_args
from fite.config import PRESETS, STAGES


def add_arguments(p: argparse.ArgumentParser) -> None:
    stage_args.add_config_arguments(p, None, default="demo")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/<preset>)")
    stage_args.add_run_arguments(p, fresh="delete what fite wrote in the run folder and redo every stage",
                      resume="continue: skip the finished stages (the default)")
    p.add_argument("--stop-after", choices=STAGES, default=None, help="stop after this stage")


def run(args: argparse.Namespace) -> int:
    from fite.demo.pipeline import run_demo

    resolved = stage_args.resolve_config(args, None, PRESETS, command="demo")
    if args.print_config:
        stage_args.print_config(resolved, None)
        return 0
    cfg = resolved.cfg
    root = args.out or Path("runs") / cfg.preset
    res = run_demo(cfg, root, seed=args.seed, fresh=args.fresh, progress=not args.no_progress,
                   stop_after=args.stop_after, device=args.device, echo=lambda line: print(line, flush=True))
    budget = f" (budget {cfg.budget_total:g} min)" if cfg.budget_minutes else ""
    print(f"fite demo: {len(res.stages)} stages, {res.total_seconds / 60:.1f} min{budget}, "
          f"peak RSS {res.peak_rss_gb:.2f} GB; report {res.report}")
    return 0
