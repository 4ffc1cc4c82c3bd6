"""stage 2: fit a new outfit's features to one scan with the networks frozen, then animate

``fite fit RUN --scan FRAME.npz``: without ``--subject`` fite builds the outfit's subject folder itself,
``RUN/fits/<name>`` (body, the scan, the run's skinning field when the body is the run's, a stage-1
template from the one scan; :func:`fite.avatar.new_outfit.prepare_outfit`), then fits as with a folder.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fite._util.stage_args import PRESET_NAMES
from fite.avatar.commands._common import add_run_settings_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fite.avatar.config import FIT_INITS, FIT_KEYS, INFERENCE_KEYS

    p.add_argument("run", type=Path, help="trained run folder (runs/<name>)")
    p.add_argument("--scan", type=Path, required=True,
                   help="the new outfit's one scan (frame .npz: pose, transl, scan_pc, scan_n; scan_v, scan_f "
                        "when its template is built)")
    p.add_argument("--subject",
                   help="the new outfit's subject folder (or name under data/); what it lacks (body, skinning "
                        "field, template) is built. Default: fite builds RUN/fits/<name> from the scan")
    p.add_argument("--name", help="name of the folder fite builds (default: the folder the scan lies in, "
                                  "<subject>/<split>/<frame>.npz, else the scan's file name)")
    p.add_argument("--body", type=Path, metavar="BODY.npz",
                   help="the scan's body (default: the subject folder's, the scan's subject folder's, else the "
                        "run's subjects')")
    p.add_argument("--template-preset", choices=PRESET_NAMES,
                   help="stage-1 preset of a template fite builds (default the run's preset, else demo)")
    p.add_argument("--template-config", type=Path, metavar="FILE", help="YAML of stage-1 settings")
    p.add_argument("--template-set", action="append", default=[], metavar="KEY=VALUE",
                   help="change a stage-1 setting, e.g. steps=600")
    p.add_argument("--skinning-preset", choices=PRESET_NAMES,
                   help="stage-0 preset when the body is not the run's (default the run's preset, else demo)")
    p.add_argument("--init", choices=FIT_INITS, help="feature initialisation (the same as --set fit_init=...)")
    p.add_argument("--iterations", type=int, help="optimisation steps (the same as --set fit_iterations=N)")
    p.add_argument("--stand-in", action="store_true", help="use the minimal body as the template")
    p.add_argument("--evaluate", type=int, default=0, metavar="N",
                   help="paper-protocol Chamfer on N test frames of the subject (or of the folder the scan "
                        "lies in)")
    p.add_argument("--no-animate", action="store_true", help="skip animating the test split")
    add_run_settings_arguments(p, INFERENCE_KEYS + FIT_KEYS)


def _template_settings(args: argparse.Namespace, extra: dict):
    """(stage-1 config, preset name) from ``--template-preset/-config/-set``; the run's preset by default."""
    from fite._util import stage_args
    from fite.avatar.new_outfit import default_preset
    from fite.template.config import PRESETS

    ns = argparse.Namespace(preset=args.template_preset or default_preset(extra), config=args.template_config,
                            set=list(args.template_set), device=args.device)
    resolved = stage_args.resolve_config(ns, "template", PRESETS, command="fit")
    return resolved.cfg, resolved.preset


def run(args: argparse.Namespace) -> int:
    import time

    from fite.avatar.animate import animate_sequence
    from fite.avatar.commands._common import print_run_config, run_overrides
    from fite.avatar.config import FIT_KEYS, INFERENCE_KEYS
    from fite.avatar.new_outfit import prepare_outfit, scan_source
    from fite.avatar.run import RunFolder, fit_outfit, load_run, run_config, test_motion
    from fite.data import Subject
    from fite.errors import DataError
    from fite.runtime import device_of

    run_folder = RunFolder(args.run)
    sets = run_overrides(args)
    sets += [f"fit_init={args.init}"] * (args.init is not None)
    sets += [f"fit_iterations={args.iterations}"] * (args.iterations is not None)
    if args.print_config:
        return print_run_config(*run_config(run_folder.root, overrides=sets, allowed=INFERENCE_KEYS + FIT_KEYS))
    cfg, extra = run_config(run_folder.root, overrides=sets, allowed=INFERENCE_KEYS + FIT_KEYS)
    tcfg, tpreset = _template_settings(args, extra)  # a typo costs no loading
    subject = None
    if args.subject is not None:
        subject = Path(args.subject) if Path(args.subject).is_dir() else Path("data") / args.subject
    tested = subject if subject is not None else scan_source(args.scan)
    if args.evaluate and (tested is None or not Subject(tested).frame_paths("test")):
        where = tested / "test" if tested is not None else f"{args.scan} (not in a subject folder)"
        raise DataError(f"{where}: no test frames for --evaluate {args.evaluate}; score new scans with "
                        f"`fite evaluate {run_folder.root} --subject NAME --scans DIR`")
    device = device_of(args)
    loaded = load_run(run_folder.root, overrides=sets, allowed=INFERENCE_KEYS + FIT_KEYS, device=device)

    def echo(line: str) -> None:
        print(line, flush=True)

    t0 = time.perf_counter()
    with run_folder.holding():
        prep = prepare_outfit(run_folder, args.scan, cfg=cfg, extra=extra, subject=subject, name=args.name,
                              body=args.body, template_cfg=tcfg, template_preset=tpreset,
                              skinning_preset=args.skinning_preset, stand_in=args.stand_in, seed=args.seed,
                              progress=not args.no_progress, echo=echo, device=device)
        res = fit_outfit(run_folder, prep.subject, prep.scan, loaded, stand_in=args.stand_in, evaluate=args.evaluate,
                         progress=not args.no_progress, test_subject=prep.source, prepared=prep.record())
        if "test" in res.info:
            t = res.info["test"]
            print(f"  {res.data.name}: test Chamfer {t['mean_chamfer']:.3e} (base {t['mean_chamfer_base']:.3e})")
        print(f"fite fit: {res.data.name} features ({res.info['init']} init) fitted in {res.info['seconds']} s "
              f"-> {res.folder}; {time.perf_counter() - t0:.1f} s in all")
        if not args.no_animate and prep.source is not None and Subject(prep.source).frame_paths("test"):
            poses, transl, _ = test_motion(Subject(prep.source))
            _, _, model, _, _ = loaded
            animate_sequence(model, res.features, res.data, poses, transl, res.folder / "animate", progress=False)
    return 0
