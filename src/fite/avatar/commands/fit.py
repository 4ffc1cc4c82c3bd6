"""stage 2: fit a new outfit's features to one scan with the networks frozen, then animate"""

from __future__ import annotations

import argparse
from pathlib import Path

from fite.avatar.commands._common import add_run_settings_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fite.avatar.config import FIT_INITS, FIT_KEYS, INFERENCE_KEYS

    p.add_argument("run", type=Path, help="trained run folder (runs/<name>)")
    p.add_argument("--scan", type=Path, required=True, help="the new outfit's one scan (frame .npz)")
    p.add_argument("--subject", required=True,
                   help="the new outfit's subject folder (or name under data/) with body + template")
    p.add_argument("--init", choices=FIT_INITS, help="feature initialisation (the same as --set fit_init=...)")
    p.add_argument("--iterations", type=int, help="optimisation steps (the same as --set fit_iterations=N)")
    p.add_argument("--stand-in", action="store_true", help="use the minimal body as the template")
    p.add_argument("--evaluate", type=int, default=0, metavar="N",
                   help="paper-protocol Chamfer on N of the subject's test frames")
    p.add_argument("--no-animate", action="store_true", help="skip animating the test split")
    add_run_settings_arguments(p, INFERENCE_KEYS + FIT_KEYS)


def run(args: argparse.Namespace) -> int:
    from fite.avatar.animate import animate_sequence
    from fite.avatar.commands._common import print_run_config, run_overrides
    from fite.avatar.config import FIT_KEYS, INFERENCE_KEYS
    from fite.avatar.run import RunFolder, fit_outfit, load_run, run_config, test_motion
    from fite.data import Subject

    run_folder = RunFolder(args.run)
    sets = run_overrides(args)
    sets += [f"fit_init={args.init}"] * (args.init is not None)
    sets += [f"fit_iterations={args.iterations}"] * (args.iterations is not None)
    if args.print_config:
        return print_run_config(*run_config(run_folder.root, overrides=sets, allowed=INFERENCE_KEYS + FIT_KEYS))
    loaded = load_run(run_folder.root, overrides=sets, allowed=INFERENCE_KEYS + FIT_KEYS)
    path = Path(args.subject)
    if not path.is_dir():
        path = Path("data") / args.subject
    with run_folder.holding():
        res = fit_outfit(run_folder, path, args.scan, loaded, stand_in=args.stand_in, evaluate=args.evaluate,
                         progress=not args.no_progress)
        if "test" in res.info:
            t = res.info["test"]
            print(f"  {res.data.name}: test Chamfer {t['mean_chamfer']:.3e} (base {t['mean_chamfer_base']:.3e})")
        print(f"fite fit: {res.data.name} features ({res.info['init']} init) fitted in {res.info['seconds']} s "
              f"-> {res.folder}")
        subj = Subject(path)
        if not args.no_animate and subj.frame_paths("test"):
            poses, transl, _ = test_motion(subj)
            _, _, model, _, _ = loaded
            animate_sequence(model, res.features, res.data, poses, transl, res.folder / "animate", progress=False)
    return 0
