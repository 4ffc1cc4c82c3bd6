"""``fite demo [--preset demo] [--out runs/demo] [--fresh]``: argparse entry points."""

from __future__ import annotations

import argparse
from pathlib import Path

from fite.config import PRESETS, STAGES

HELP = "the embedded default end to end: Anny body, 3 synthetic outfits, stages 0-2, evaluation, report"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", choices=list(PRESETS), default="demo",
                   help="tiny (CI smoke test, ~3 min), demo (default, ~15 min on 2 cores), cpu-small, paper")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/<preset>)")
    p.add_argument("--fresh", action="store_true", help="delete the run folder and redo every stage")
    p.add_argument("--stop-after", choices=STAGES, default=None, help="stop after this stage")


def run(args: argparse.Namespace) -> int:
    from fite.config import preset
    from fite.demo.pipeline import run_demo

    cfg = preset(args.preset)
    root = args.out or Path("runs") / args.preset
    res = run_demo(cfg, root, seed=args.seed, fresh=args.fresh, progress=not args.no_progress,
                   stop_after=args.stop_after, device=args.device, echo=lambda line: print(line, flush=True))
    budget = f" (budget {cfg.budget_total:g} min)" if cfg.budget_minutes else ""
    print(f"fite demo: {len(res.stages)} stages, {res.total_seconds / 60:.1f} min{budget}, "
          f"peak RSS {res.peak_rss_gb:.2f} GB; report {res.report}")
    return 0
