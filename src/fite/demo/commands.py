"""the embedded default end to end: Anny body, 3 synthetic outfits, stages 0-2, evaluation, report

``fite demo [--preset demo] [--out runs/demo] [--fresh]``: argparse entry points.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fite._util import stage_args
from fite.config import BASELINES, PRESETS, STAGES


def add_arguments(p: argparse.ArgumentParser) -> None:
    stage_args.add_config_arguments(p, None, default="demo")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/<preset>)")
    stage_args.add_run_arguments(p, fresh="delete what fite wrote in the run folder and redo every stage",
                      resume="continue: skip the finished stages (the default)")
    p.add_argument("--stop-after", choices=STAGES, default=None, help="stop after this stage")
    p.add_argument("--baselines", nargs="+", choices=BASELINES, metavar="METHOD",
                   help="also train these methods (pop, snarf, scanimate) on the same data and evaluate them "
                        "beside fite in one table (the baselines stage; outside the time budget). POP shares "
                        "fite's settings; SNARF and SCANimate take their own preset of the same name. Same as "
                        "--set baselines=pop,scanimate")


def run(args: argparse.Namespace) -> int:
    from fite.demo.pipeline import run_demo

    if args.baselines:
        args.set = [*args.set, f"baselines={','.join(args.baselines)}"]
    resolved = stage_args.resolve_config(args, None, PRESETS, command="demo")
    if args.print_config:
        stage_args.print_config(resolved, None)
        return 0
    cfg = resolved.cfg
    root = args.out or Path("runs") / cfg.preset
    res = run_demo(cfg, root, seed=args.seed, fresh=args.fresh, progress=not args.no_progress,
                   stop_after=args.stop_after, device=args.device, echo=lambda line: print(line, flush=True))
    budget = f" (budget {cfg.budget_total:g} min)" if cfg.budget_minutes else ""
    extra = sum(s.seconds for s in res.stages if s.name == "baselines")
    baselines = f" + baselines {extra / 60:.1f} min" if extra else ""
    print(f"fite demo: {len(res.stages)} stages, {(res.total_seconds - extra) / 60:.1f} min{budget}{baselines}, "
          f"peak RSS {res.peak_rss_gb:.2f} GB; report {res.report}")
    return 0
