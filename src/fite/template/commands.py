"""stage 1: implicit canonical template (occupancy through the fixed skinning) -> template.npz

``fite template``: train the implicit canonical template of a subject and extract it (stage 1, §3).

    fite template data/<subject> [data/<subject2> ...] [--nproc N] [--preset auto|tiny|demo|cpu-small|paper] [--config FILE]
                  [--set KEY=VALUE ...] [--steps N] [--correspondences pool|per-step] [--threads N]
                  [--resume | --fresh] [--tensorboard] [--print-config]

Reads ``body.npz``, ``fite/skinning.npz`` (refused if made for another body) and the training scans;
writes ``fite/template.npz`` (published keys + provenance), ``fite/template.ply``, ``fite/template.png``
and, under ``fite/template_run/``, checkpoints, ``log.jsonl``, ``loss.png`` (redrawn at every checkpoint)
and, with ``--tensorboard``, ``tensorboard/`` (the log's scalars).
"""

from __future__ import annotations

import argparse
import os

from fite._util import stage_args


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("subjects", nargs="+", metavar="subject",
                   help="subject folder(s) with body.npz, train/ and fite/skinning.npz; several are spread "
                        "over the ranks of `torchrun -m fite template` (or --nproc), one at a time per rank; one "
                        "subject on several ranks is trained by all of them together (DDP)")
    stage_args.add_config_arguments(p, "template")
    p.add_argument("--steps", type=int, help="optimiser steps (the same as --set steps=N)")
    p.add_argument("--correspondences", choices=("pool", "per-step"),
                   help="reuse a per-frame correspondence pool or solve every step (--set correspondences=...)")
    p.add_argument("--threads", type=int,
                   help="torch threads (default: every core; use 1 when other work shares the cores, "
                        "where two threads run the MLP 3-5x slower than one)")
    stage_args.add_run_arguments(p, fresh="delete the earlier checkpoints and log first",
                      resume="continue from the latest checkpoint")
    p.add_argument("--nproc", type=int, metavar="N",
                   help="build the subjects' templates in N local processes (launches torchrun; each "
                        "process takes every N-th subject, with cores / N threads)")
    p.add_argument("--tensorboard", action="store_true",
                   help="also write the log's losses and learning rate as TensorBoard scalars to "
                        "<subject>/fite/template_run/tensorboard/ (needs `pip install tensorboard`)")


def default_threads() -> int:
    """Every core: on an idle 2-core machine two threads run the cpu-small network 1.45× faster than one
    (runs that share the cores with other work want ``--threads 1``)."""
    return os.cpu_count() or 1


def local_rank() -> int:
    """This process's ``LOCAL_RANK`` (torchrun's; 0 without it)."""
    return int(os.environ.get("LOCAL_RANK", "0"))


def run(args: argparse.Namespace) -> int:
    from fite import runtime
    from fite._util.checkpoints import latest_checkpoint
    from fite._util.ranks import launch, rank_and_world
    from fite.data import Subject
    from fite.errors import ConfigError
    from fite.template.build import run_template
    from fite.template.config import PRESETS

    shortcuts = {"steps": args.steps, "correspondences": args.correspondences}
    args.set = [f"{k}={v}" for k, v in shortcuts.items() if v is not None] + list(args.set)
    resolved = stage_args.resolve_config(args, "template", PRESETS, command="template")  # a typo costs no loading
    if args.print_config:
        stage_args.print_config(resolved, "template")
        return 0
    if args.nproc is not None and args.nproc < 1:
        raise ConfigError(f"--nproc {args.nproc}: expected at least 1")
    if args.tensorboard:
        from fite._util.tensorboard import require_tensorboard

        require_tensorboard()  # before any data is read
    rank, world = rank_and_world()
    if args.nproc and args.nproc > 1 and world <= 1:
        _check_ranks(len(args.subjects), args.nproc)  # one line here, not one per rank
        return launch("template", args.nproc, args.threads)
    runtime.setup(num_threads=args.threads if args.threads is not None else default_threads())
    subjects = [Subject(p) for p in args.subjects]  # every folder checked on every rank before any work
    if world > 1 and len(subjects) == 1:  # one template on every rank: DDP inside it
        return _one_template_on_ranks(subjects[0], resolved, args)
    _check_ranks(len(subjects), world)
    for subject in subjects[rank::world]:
        run_dir = subject.template_run_dir
        stage_args.refuse_silent_rerun(latest_checkpoint(run_dir) is not None, args, run_dir)
    device = runtime.rank_device(runtime.device_of(args), local_rank() if world > 1 else None)
    print(f"fite template: settings {resolved.source}; device {device}"
          + (f" (rank {rank} of {world})" if world > 1 else ""))
    for subject in subjects[rank::world]:
        res = run_template(subject, resolved.cfg, preset=resolved.preset, seed=args.seed, resume=args.resume,
                           fresh=args.fresh, progress=not args.no_progress and world <= 1,
                           tensorboard=args.tensorboard, device=device)
        s = res.stats
        print(f"fite template: {subject.template_path}: {len(res.verts_mesh)} vertices, "
              f"{len(res.faces_mesh)} faces, {len(res.verts_downsampled)} points; steps {s['steps']}, pool "
              f"{s['pool_build_s']:.1f} s, train {s['train_s']:.1f} s, extract {s['extract_s']:.1f} s, FPS "
              f"{s['fps_s']:.1f} s, total {s['total_s']:.1f} s; conditioning of frame {res.extraction_frame}",
              flush=True)
    return 0


def _check_ranks(num_subjects: int, world: int) -> None:
    """One subject (DDP inside its template) or at least as many subjects as ranks."""
    from fite.errors import ConfigError

    if world > 1 and 1 < num_subjects < world:
        raise ConfigError(f"{num_subjects} subjects on {world} ranks: give one subject (DDP inside its "
                          "template) or at least as many subjects as ranks")


def _one_template_on_ranks(subject, resolved, args: argparse.Namespace) -> int:
    """One subject's template trained by every rank together (DDP; rank 0 extracts and writes)."""
    from fite import runtime
    from fite._util.checkpoints import latest_checkpoint
    from fite._util.distributed import exit_group, from_env, leave_together
    from fite.template.build import run_template

    ctx = from_env(str(runtime.device_of(args)))
    group = exit_group()
    device = runtime.rank_device(runtime.device_of(args), ctx.local_rank)
    run_dir = subject.template_run_dir
    stage_args.refuse_silent_rerun(latest_checkpoint(run_dir) is not None, args, run_dir)
    if ctx.is_main:
        print(f"fite template: settings {resolved.source}; one template on {ctx.world} ranks ({ctx.backend})")
    res = run_template(subject, resolved.cfg, preset=resolved.preset, seed=args.seed, resume=args.resume,
                       fresh=args.fresh, progress=not args.no_progress, dist_ctx=ctx, tensorboard=args.tensorboard,
                       device=device)
    if res is not None:
        print(f"fite template: {subject.template_path}: {len(res.verts_mesh)} vertices, {res.stats['steps']} steps, "
              f"train {res.stats['train_s']:.1f} s", flush=True)
    leave_together(group)
    return 0
