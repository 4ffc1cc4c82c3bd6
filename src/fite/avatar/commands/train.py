"""stage 2: train the shared point avatar on one or more subjects (runs/<name>)"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from fite._util import stage_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", type=Path, help="run folder (runs/<name>)")
    p.add_argument("--subjects", nargs="+", help="subject folders (data/a data/b ...)")
    p.add_argument("--method", choices=("fite", "pop", "snarf", "scanimate"),
                   help="fite (default); the POP baseline on the body's UV posmaps (needs no template; "
                        "its published constants replace FITE's where they differ: docs/baselines.md); or "
                        "an implicit baseline, one model per outfit with its own learned skinning and its own "
                        "settings: snarf (--set snarf.KEY=VALUE) or scanimate (--set scanimate.KEY=VALUE)")
    stage_args.add_config_arguments(p, "avatar")
    stage_args.add_run_arguments(p, fresh="delete what an earlier training wrote in the run folder first",
                      resume="continue from the latest checkpoint with the run's own settings "
                             "(--set may change them)")
    p.add_argument("--epochs", type=int, help="training epochs (the same as --set epochs=N)")
    p.add_argument("--stand-in", action="store_true",
                   help="use the canonical minimal body as template (no stage-1 template needed)")
    p.add_argument("--evaluate", type=int, default=0, metavar="N",
                   help="after training, `fite evaluate` on N test frames per subject (report/ in the run)")
    p.add_argument("--threads", type=int, help="torch threads (fixed threads make resume bitwise); per rank")
    p.add_argument("--tensorboard", action="store_true",
                   help="also write the log's losses and learning rates as TensorBoard scalars to "
                        "RUN/tensorboard/ (needs `pip install tensorboard`; not recorded in the run: "
                        "pass it again with --resume)")
    p.add_argument("--nproc", type=int, metavar="N",
                   help="train on N processes of this machine (DDP; launches `torchrun --nproc-per-node N "
                        "-m fite train ...`; the global batch stays batch_size, each rank takes 1/N of it)")


def run(args: argparse.Namespace) -> int:
    from fite._util.distributed import DistContext, from_env, local_slice
    from fite._util.ranks import launch, rank_and_world
    from fite.avatar import config as C
    from fite.avatar.run import RunFolder, run_facts, train_run
    from fite.errors import ConfigError

    if args.nproc is not None and args.nproc < 1:
        raise ConfigError(f"--nproc {args.nproc}: expected at least 1")
    if args.tensorboard:
        from fite._util.tensorboard import require_tensorboard

        require_tensorboard()  # before any data is read
    from fite import runtime

    device = runtime.device_of(args)
    dist_ctx = from_env(str(device))
    device = runtime.rank_device(device, dist_ctx.local_rank if dist_ctx is not None else None)
    if args.threads:
        runtime.set_threads(args.threads)
    run_folder = RunFolder(args.run)
    implicit = _implicit_method(args, run_folder)
    if implicit is not None:
        return _train_implicit(args, run_folder, implicit)
    sets = [*args.set, *([f"epochs={args.epochs}"] if args.epochs is not None else [])]
    if args.resume and run_folder.is_run:
        cfg, facts = C.load_config(run_folder.config_path)
        if args.subjects and [str(Path(s).resolve()) for s in args.subjects] != facts["subjects"]:
            raise ConfigError(f"{run_folder.config_path}: the run was trained on {facts['subjects']}; "
                              "--resume needs the same --subjects (or none)")
        cfg = C.apply_sets(cfg, sets)
        if args.method and args.method != cfg.method:
            raise ConfigError(f"{run_folder.config_path}: the run was trained with method {cfg.method}; "
                              f"--resume cannot switch it to {args.method} (--fresh starts over)")
        if args.preset or args.config:  # asked for settings: they must be the run's (the demo's re-runs)
            asked = stage_args.resolve_config(argparse.Namespace(**{**vars(args), "set": sets}), "avatar",
                                              C.PRESETS, command="train",
                                              adjust=C.method_adjust(args.method or cfg.method)).cfg
            changed = [f.name for f in dataclasses.fields(cfg) if getattr(cfg, f.name) != getattr(asked, f.name)]
            if changed:
                raise ConfigError(f"{run_folder.config_path}: the run was trained with other settings "
                                  f"({', '.join(changed[:4])}); --resume continues its own (change one with "
                                  "--set), --fresh starts over with these")
        source = f"{run_folder.config_path}" + (f" + {len(sets)} --set" if sets else "")
    else:
        args.set = sets
        resolved = stage_args.resolve_config(args, "avatar", C.PRESETS, command="train",
                                             adjust=C.method_adjust(args.method))
        if args.print_config:
            stage_args.print_config(resolved, "avatar")
            return 0
        if not args.subjects:
            raise ConfigError("--subjects: at least one subject folder is needed")
        cfg, source = resolved.cfg, resolved.source
        facts = run_facts(args.subjects, preset=resolved.preset, stand_in=args.stand_in, seed=args.seed)
    if args.print_config:
        from fite.avatar.commands._common import print_run_config

        return print_run_config(cfg, facts)
    stage_args.refuse_silent_rerun(run_folder.has_checkpoints(), args, run_folder.root)
    if args.nproc and args.nproc > 1 and rank_and_world()[1] <= 1:  # settings checked here, once, first
        local_slice(list(range(cfg.batch_size)), DistContext(0, args.nproc, 0, "gloo"))
        return launch("train", args.nproc, args.threads)
    main = dist_ctx is None or dist_ctx.is_main
    if main:
        print(f"fite train: settings {source}")
    if dist_ctx is not None:
        from fite._util.distributed import exit_group, leave_together

        group = exit_group()
    train_run(run_folder, cfg, facts, resume=args.resume, fresh=args.fresh, evaluate=args.evaluate,
              progress=not args.no_progress, echo=print if main else (lambda *_: None), dist_ctx=dist_ctx,
              tensorboard=args.tensorboard, device=device)
    if dist_ctx is not None:
        leave_together(group)
    return 0


def _implicit_method(args: argparse.Namespace, run_folder) -> str | None:
    """``--method snarf|scanimate``, or ``--resume`` of a run whose config names one; else None."""
    from fite.template.implicit_runs import IMPLICIT_METHODS, run_method

    if args.method in IMPLICIT_METHODS:
        return args.method
    if args.method is None and args.resume:
        return run_method(run_folder.root)
    return None


def _train_implicit(args: argparse.Namespace, run_folder, name: str) -> int:
    """``fite train RUN --method snarf|scanimate``: one model per outfit (``fite.template.implicit_runs``)."""
    from fite import runtime
    from fite._util.settings import parse_sets, replace_from
    from fite.avatar.run import run_facts
    from fite.errors import ConfigError
    from fite.template.implicit_runs import implicit_method

    method = implicit_method(name)
    if args.epochs is not None or args.nproc or args.stand_in or args.evaluate:
        raise ConfigError(f"--method {name}: --epochs, --nproc, --stand-in and --evaluate are fite/POP options; "
                          f"use --set {name}.KEY=VALUE and `fite evaluate`")
    if args.threads:
        runtime.set_threads(args.threads)
    if args.resume and run_folder.config_path.is_file():
        loaded = method.load_config(run_folder.config_path)
        if loaded is None:
            raise ConfigError(f"{run_folder.config_path}: the run was not trained with method {name}; --resume "
                              "cannot switch it (--fresh starts over)")
        cfg, facts = loaded
        sets = parse_sets(args.set)
        cfg = replace_from(cfg, {**{k: v for k, v in sets.items() if k != name}, **sets.get(name, {})},
                           where="--set").validate()
        source = f"{run_folder.config_path}" + (f" + {len(args.set)} --set" if args.set else "")
    else:
        resolved = stage_args.resolve_config(args, name, method.presets, command="train")
        if args.print_config:
            stage_args.print_config(resolved, name)
            return 0
        if not args.subjects:
            raise ConfigError("--subjects: at least one subject folder is needed")
        cfg, source = resolved.cfg, resolved.source
        facts = run_facts(args.subjects, preset=resolved.preset, stand_in=False, seed=args.seed)
    if args.print_config:
        stage_args.print_config(stage_args.Resolved(cfg, facts["preset"], source), name)
        return 0
    stage_args.refuse_silent_rerun(run_folder.has_checkpoints() or bool(method.checkpoints(run_folder.root)), args,
                                   run_folder.root)
    device = runtime.device_of(args)
    print(f"fite train: method {name}, settings {source}; device {device}")
    method.train_run(run_folder.root, cfg, facts, resume=args.resume, fresh=args.fresh,
                     progress=not args.no_progress, device=device)
    return 0
