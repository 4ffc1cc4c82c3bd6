"""``fite train``, ``fite animate`` and ``fite fit``: load inputs, call one stage function, save.

Run layout: ``runs/<name>/{config.yaml, checkpoints/, log.jsonl, outputs/, report/, fits/<subject>/}``.
``config.yaml`` records the resolved avatar config, the preset, the subjects, the seed and whether
stand-in templates were used, so ``animate`` and ``fit`` rebuild exactly what was trained.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from fite import __version__
from fite._util.io import atomic_write
from fite._util.owned import folder_kind, owned_folder
from fite.avatar import config as C
from fite.avatar import io
from fite.avatar.animate import animate_sequence, evaluate_frames, render_pair
from fite.avatar.fit import fit_features, transfer_features
from fite.avatar.model import AvatarModel, SubjectData
from fite.avatar.train import load_frames, save_loss_curves, to_train_frame, train_avatar
from fite.data import NEEDS, Subject, read_frame
from fite.errors import ConfigError, DataError

RUN_KIND = "avatar run"


@contextlib.contextmanager
def holding_run(run_dir: str | Path, out: str | Path | None = None):
    """Lock a trained run folder (and record what is written) while a command writes into it, so a
    second process on it refuses; an ``out`` outside the run, or a folder that is not a run (the
    command's own loading then says why), is used without the lock. A run made by ``fite demo`` keeps
    its own kind of manifest."""
    run_dir = Path(run_dir)
    outside = out is not None and not Path(out).resolve().is_relative_to(run_dir.resolve())
    if outside or not (run_dir / "config.yaml").is_file():
        yield
        return
    with owned_folder(run_dir, folder_kind(run_dir) or RUN_KIND, legacy_marker="config.yaml"):
        yield

log = logging.getLogger(__name__)

TRAIN_HELP = "stage 2: train the shared point avatar on one or more subjects (runs/<name>)"
ANIMATE_HELP = "stage 2: posed point clouds (PLY + GIF, optional meshes) of a trained avatar for a motion"
FIT_HELP = "stage 2: fit a new outfit's features to one scan with the networks frozen, then animate"


def _config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", choices=sorted(C.PRESETS), default=None,
                   help="settings preset (default paper; cpu-small for 2-core CPUs)")
    p.add_argument("--config", type=Path, help="YAML file of avatar settings over the preset")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override one setting")


def _resolve_config(args) -> C.AvatarConfig:
    cfg = C.preset(args.preset or "paper")
    if args.config:
        blob = C.read_yaml_mapping(args.config, "avatar settings")
        cfg = C.from_dict(blob.get("avatar", blob), base=cfg, where=str(args.config))
    return C.apply_sets(cfg, args.set)


def _subject_datas(paths: list[str], cfg: C.AvatarConfig, stand_in: bool, seed: int
                   ) -> tuple[list[Subject], list[SubjectData]]:
    subjects = [Subject(p) for p in paths]
    names = [s.name for s in subjects]
    if len(set(names)) != len(names):
        raise DataError(f"--subjects: subject names must be unique; got {names}")
    datas = [io.subject_data(s.name, s.body, io.load_subject_template(s, cfg, stand_in=stand_in,
                                                                         seed=seed), cfg,
                             where=str(s.artefact_dir / "template.npz")) for s in subjects]
    return subjects, datas


# ----------------------------------------------------------------------------------- train
def train_add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", type=Path, help="run folder (runs/<name>)")
    p.add_argument("--subjects", nargs="+", help="subject folders (data/a data/b ...)")
    _config_args(p)
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint")
    p.add_argument("--epochs", type=int, help="override the number of epochs")
    p.add_argument("--stand-in", action="store_true",
                   help="use the canonical minimal body as template (no stage-1 template needed)")
    p.add_argument("--evaluate", type=int, default=0, metavar="N",
                   help="after training, paper-protocol Chamfer on N test frames per subject")
    p.add_argument("--threads", type=int, help="torch threads (fixed threads make resume bitwise)")


def _preview(run_dir: Path, subjects: list[SubjectData]):
    def preview(step: int, out, batch) -> None:
        from fite.viz import contact_sheet, save_png

        imgs, labels = [], []
        for b, fr in enumerate(batch[:2]):
            x = out.x[b].detach().numpy()
            imgs += render_pair(x, out.n[b].detach().numpy(), fr.points.numpy(), fr.normals.numpy(),
                                size=192)
            labels += [f"{subjects[fr.subject_id].name} {fr.name} pred", "scan"]
        save_png(run_dir / "outputs" / f"preview-step-{step:09d}.png",
                 contact_sheet(imgs, ncols=4, labels=labels, title=f"fite train step {step}"))
    return preview


def train_run(args) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    run_dir = Path(args.run)
    cfg_path = run_dir / "config.yaml"
    if args.resume and cfg_path.is_file():
        cfg, extra = C.load_config(cfg_path)
        if args.subjects and [str(Path(s).resolve()) for s in args.subjects] != extra["subjects"]:
            raise ConfigError(f"{cfg_path}: the run was trained on {extra['subjects']}; "
                              "--resume needs the same --subjects (or none)")
        cfg = C.apply_sets(cfg, args.set)
    else:
        if not args.subjects:
            raise ConfigError("--subjects: at least one subject folder is needed")
        cfg = _resolve_config(args)
        extra = {"fite_version": __version__, "preset": args.preset or "paper",
                 "subjects": [str(Path(s).resolve()) for s in args.subjects],
                 "stand_in": bool(args.stand_in), "seed": int(args.seed)}
    if args.epochs is not None:
        cfg = C.from_dict({"epochs": args.epochs}, base=cfg, where="--epochs")
    with owned_folder(run_dir, RUN_KIND, legacy_marker="config.yaml"):
        C.save_config(cfg_path, cfg, extra)
        subjects, datas = _subject_datas(extra["subjects"], cfg, extra["stand_in"], extra["seed"])
        frames = [f for i, s in enumerate(subjects) for f in load_frames(s, i, cfg, seed=extra["seed"])]
        print(f"fite train: {len(subjects)} subject(s), {len(frames)} frames, preset {extra['preset']}, "
              f"{cfg.posmap_size}² posmaps, {cfg.num_points} points; run {run_dir}")
        t0 = time.perf_counter()
        state = train_avatar(datas, frames, cfg, run_dir=run_dir, seed=extra["seed"], resume=args.resume,
                             progress=not args.no_progress, preview=_preview(run_dir, datas))
        secs = time.perf_counter() - t0
        save_loss_curves(run_dir / "report" / "loss_curves.png", state.history)
        report = {"steps": state.step, "train_seconds": round(secs, 1),
                  "final_loss": state.history[-1][2] if state.history else None}
        if args.evaluate:
            g = state.features.g.detach()
            datas = attach_novelty(state.model, g, datas, [_training_poses(s) for s in subjects])
            report["test"] = _evaluate(state.model, g, subjects, datas, cfg, args.evaluate, run_dir)
        with atomic_write(run_dir / "report" / "train.json", "w") as f:
            json.dump(report, f, indent=2)
        print(f"fite train: {state.step} steps in {secs:.0f} s; report in {run_dir / 'report'}")
        return 0


def _evaluate(model, feats, subjects, datas, cfg, n, run_dir: Path) -> dict:
    from fite.viz import contact_sheet, save_png

    res, imgs, labels = {}, [], []
    for i, (s, sd) in enumerate(zip(subjects, datas, strict=True)):
        test = load_frames(s, i, cfg, split="test")
        r = evaluate_frames(model, feats[i], sd, test, max_frames=n)
        res[s.name] = r
        print(f"  {s.name}: test Chamfer avatar {r['mean_chamfer']:.3e}  base "
              f"{r['mean_chamfer_base']:.3e}  ratio {r['mean_chamfer'] / r['mean_chamfer_base']:.2f}")
        from fite.avatar.animate import predict

        fr = test[len(test) // 2]
        pr = predict(model, feats[i], sd, fr.pose[None], fr.transl[None])
        imgs += render_pair(pr.x[0].numpy(), pr.n[0].numpy(), (fr.points + fr.transl).numpy(),
                            fr.normals.numpy(), size=256)
        labels += [f"{s.name} {fr.name} avatar", "ground truth"]
    save_png(run_dir / "report" / "test_predictions.png",
             contact_sheet(imgs, ncols=4, labels=labels, title="test frames: avatar vs scan"))
    return res


# ----------------------------------------------------------------------------------- loading a run
def _training_poses(subject: Subject) -> torch.Tensor:
    """(T, J, 3) float32 poses of a subject's training frames."""
    poses = [read_frame(p, num_joints=subject.num_joints).pose for p in subject.frame_paths("train")]
    if not poses:
        raise DataError(f"{subject.root / 'train'}: no training frames for the novelty gate's reference")
    return torch.as_tensor(np.stack(poses), dtype=torch.float32).reshape(len(poses), -1, 3)


def attach_novelty(model: AvatarModel, feats: torch.Tensor, datas: list[SubjectData],
                   poses: list[torch.Tensor]) -> list[SubjectData]:
    """SubjectData with their novelty-gate references (unchanged when the gate is off)."""
    import dataclasses

    from fite.avatar.novelty import build_reference

    if not model.cfg.novelty_gate:
        return datas
    return [dataclasses.replace(sd, novelty=build_reference(model, feats[i], sd, poses[i],
                                                            max_frames=model.cfg.novelty_frames))
            for i, sd in enumerate(datas)]


def _with_run_reference(model: AvatarModel, g: torch.Tensor, sd: SubjectData, extra: dict) -> SubjectData:
    """A fitted outfit's SubjectData with its gate reference: the run's training poses seen through
    its own template (unchanged when the gate is off)."""
    if not model.cfg.novelty_gate:
        return sd
    poses = torch.cat([_training_poses(Subject(p)) for p in extra["subjects"]])
    (sd,) = attach_novelty(model, g[None], [sd], [poses])
    return sd


def load_run(run_dir: Path, *, overrides: list[str] | None = None
             ) -> tuple[C.AvatarConfig, dict, AvatarModel, torch.Tensor, list]:
    """(config, run facts, eval-mode model, (S, C, N) features, SubjectData list) of a run.

    ``overrides`` (``key=value``) change inference-only settings such as ``novelty_gate``.
    """
    cfg, extra = C.load_config(run_dir / "config.yaml")
    for item in overrides or ():
        key = item.split("=", 1)[0].strip().removeprefix("avatar.")
        if key not in C.INFERENCE_KEYS:
            raise ConfigError(f"--set {item!r}: {key!r} is fixed by training; a trained run takes only "
                              f"{', '.join(C.INFERENCE_KEYS)}")
    cfg = C.apply_sets(cfg, overrides)
    ckpt = io.latest_checkpoint(run_dir)
    if ckpt is None:
        raise DataError(f"{run_dir / 'checkpoints'}: no checkpoint; train the run first")
    blob = io.load_checkpoint(ckpt)
    model = AvatarModel(cfg)
    io.load_model(model, blob, ckpt)
    model.eval()
    subjects, datas = _subject_datas(extra["subjects"], cfg, extra["stand_in"], extra["seed"])
    if cfg.novelty_gate:
        datas = attach_novelty(model, blob["features"], datas, [_training_poses(s) for s in subjects])
    return cfg, extra, model, blob["features"], datas


def _find_subject(run_dir: Path, name: str, extra: dict, datas, feats, cfg, model: AvatarModel):
    names = [d.name for d in datas]
    if name in names:
        i = names.index(name)
        return datas[i], feats[i], Subject(extra["subjects"][i])
    fit_dir = run_dir / "fits" / name
    if (fit_dir / "features.pt").is_file():
        info = json.loads((fit_dir / "fit.json").read_text())
        subj = Subject(info["subject"])
        _, (sd,) = _subject_datas([info["subject"]], cfg, info["stand_in"], 0)
        g = torch.load(fit_dir / "features.pt", weights_only=True)
        return _with_run_reference(model, g, sd, extra), g, subj
    raise DataError(f"{run_dir}: no subject {name!r}; trained: {', '.join(names)}; fitted: "
                    f"{', '.join(p.name for p in (run_dir / 'fits').glob('*')) or 'none'}")


def _motion(path: Path | None, subj: Subject, frames: int | None):
    body = subj.body
    if path is None:
        fr = [read_frame(p, num_joints=subj.num_joints) for p in subj.frame_paths("test")]
        if not fr:
            raise DataError(f"{subj.root / 'test'}: no test frames; pass --motion")
        poses = torch.as_tensor(np.stack([f.pose for f in fr]))
        transl = torch.as_tensor(np.stack([f.transl for f in fr]))
        fps = 10.0
    elif path.suffix.lower() == ".bvh":
        from fite.motion import read_bvh, retarget_bvh

        seq = retarget_bvh(read_bvh(path), body, fps=30.0)
        poses, transl, fps = seq.poses, seq.transl, seq.fps
    else:
        from fite.motion.sequence import MotionSequence

        seq = MotionSequence.load(path, body=body)
        poses, transl, fps = seq.poses, seq.transl, seq.fps
    if frames:
        idx = np.linspace(0, len(poses) - 1, min(frames, len(poses))).round().astype(int)
        poses, transl = poses[idx], transl[idx]
    return poses.float(), transl.float(), fps


# ----------------------------------------------------------------------------------- animate
def animate_add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", type=Path, help="trained run folder (runs/<name>)")
    p.add_argument("--subject", required=True, help="a trained subject's name, or a fitted one")
    p.add_argument("--motion", type=Path, help="X.bvh (retargeted) or X.npz motion; default: test split")
    p.add_argument("--out", type=Path, help="output folder (default runs/<name>/outputs/animate-<subject>)")
    p.add_argument("--frames", type=int, help="N frames spread over the motion (default all)")
    p.add_argument("--meshes", action="store_true", help="also write screened-Poisson meshes")
    p.add_argument("--no-gif", action="store_true", help="skip animation.gif")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override an inference setting of the run, e.g. novelty_gate=false")


def animate_run(args) -> int:
    run_dir = Path(args.run)
    cfg, extra, model, feats, datas = load_run(run_dir, overrides=args.set)
    sd, g, subj = _find_subject(run_dir, args.subject, extra, datas, feats, cfg, model)
    poses, transl, fps = _motion(args.motion, subj, args.frames)
    out = args.out or run_dir / "outputs" / f"animate-{args.subject}"
    t0 = time.perf_counter()
    with holding_run(run_dir, out):
        paths = animate_sequence(model, g, sd, poses, transl, out, meshes=args.meshes,
                                 gif=not args.no_gif, fps=min(fps, 30.0), progress=not args.no_progress)
    secs = time.perf_counter() - t0
    print(f"fite animate: {len(paths)} frames of {args.subject} in {secs:.1f} s -> {out}")
    return 0


# ----------------------------------------------------------------------------------- fit
def fit_add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", type=Path, help="trained run folder (runs/<name>)")
    p.add_argument("--scan", type=Path, required=True, help="the new outfit's one scan (frame .npz)")
    p.add_argument("--subject", required=True,
                   help="the new outfit's subject folder (or name under data/) with body + template")
    p.add_argument("--init", choices=C.FIT_INITS, help="feature initialisation (default: config)")
    p.add_argument("--iterations", type=int, help="optimisation steps (default: config)")
    p.add_argument("--stand-in", action="store_true", help="use the minimal body as the template")
    p.add_argument("--evaluate", type=int, default=0, metavar="N",
                   help="paper-protocol Chamfer on N of the subject's test frames")
    p.add_argument("--no-animate", action="store_true", help="skip animating the test split")


def fit_run(args) -> int:
    run_dir = Path(args.run)
    cfg, extra, model, feats, datas = load_run(run_dir)
    with holding_run(run_dir):
        return _fit(args, run_dir, cfg, extra, model, feats, datas)


def _fit(args, run_dir: Path, cfg: C.AvatarConfig, extra: dict, model: AvatarModel, feats: torch.Tensor,
         datas: list[SubjectData]) -> int:
    path = Path(args.subject)
    if not path.is_dir():
        path = Path("data") / args.subject
    subj = Subject(path)
    if subj.name in [d.name for d in datas]:
        raise DataError(f"--subject {subj.name}: already trained in {run_dir}; fit a new outfit")
    _, (sd,) = _subject_datas([str(path.resolve())], cfg, args.stand_in, 0)
    scan = to_train_frame(read_frame(args.scan, needs=NEEDS["avatar"], num_joints=subj.num_joints), 0, cfg,
                          np.random.default_rng(0))
    mode = args.init or cfg.fit_init
    g0 = transfer_features(sd.points, datas, feats, mode=mode)
    t0 = time.perf_counter()
    res = fit_features(model, sd, scan, g0, cfg, iterations=args.iterations,
                       progress=not args.no_progress)
    out = run_dir / "fits" / subj.name
    with atomic_write(out / "features.pt") as f:
        torch.save(res.g, f)
    sd = _with_run_reference(model, res.g, sd, extra)
    info = {"subject": str(path.resolve()), "scan": str(Path(args.scan).resolve()), "init": mode,
            "stand_in": bool(args.stand_in), "iterations": len(res.losses),
            "seconds": round(time.perf_counter() - t0, 1), "loss_first": res.losses[0],
            "loss_last": res.losses[-1], "s2m_last": res.s2m[-1]}
    if args.evaluate:
        test = load_frames(subj, 0, cfg, split="test")
        info["test"] = evaluate_frames(model, res.g, sd, test, max_frames=args.evaluate)
        print(f"  {subj.name}: test Chamfer {info['test']['mean_chamfer']:.3e} (base "
              f"{info['test']['mean_chamfer_base']:.3e})")
    with atomic_write(out / "fit.json", "w") as f:
        json.dump(info, f, indent=2)
    print(f"fite fit: {subj.name} features ({mode} init) fitted in {info['seconds']} s -> {out}")
    if not args.no_animate and subj.frame_paths("test"):
        poses, transl, _ = _motion(None, subj, None)
        animate_sequence(model, res.g, sd, poses, transl, out / "animate", progress=False)
    return 0
