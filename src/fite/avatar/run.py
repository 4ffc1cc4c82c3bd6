"""A training run of stage 2 as a folder (``RunFolder``), and the library entry points on it.

Layout of ``runs/<name>/``: ``config.yaml`` (the resolved avatar config, the preset, the subjects, the
seed and whether stand-in templates were used, so ``animate`` and ``fit`` rebuild exactly what was
trained), ``checkpoints/``, ``log.jsonl``, ``outputs/``, ``report/``, ``fits/<subject>/`` and, with
``fite train --tensorboard``, ``tensorboard/``.
:func:`train_run`, :func:`load_run`, :func:`find_subject` and :func:`fit_outfit` are what the
``fite train|animate|fit|evaluate`` commands call.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fite import __version__
from fite._util.io import atomic_write
from fite._util.owned import folder_kind, owned_folder
from fite.avatar import config as C
from fite.avatar import io
from fite.avatar.animate import evaluate_frames, render_pair
from fite.avatar.fit import fit_features, transfer_features
from fite.avatar.methods import AvatarNetworks, MethodSubject, make_model, uses_template
from fite.avatar.model import AvatarModel, SubjectData
from fite.avatar.train import load_frames, save_loss_curves, to_train_frame, train_avatar
from fite.data import NEEDS, Subject, read_frame
from fite.errors import ConfigError, DataError

__all__ = ["RUN_KIND", "RunFolder", "train_run", "load_run", "find_subject", "fit_outfit", "attach_novelty",
           "training_poses", "subject_datas", "run_config"]

RUN_KIND = "avatar run"


@dataclass(frozen=True)
class RunFolder:
    """The paths of a training run; ``root`` is ``runs/<name>``."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def config_path(self) -> Path:
        return self.root / "config.yaml"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def outputs(self) -> Path:
        return self.root / "outputs"

    @property
    def report(self) -> Path:
        return self.root / "report"

    @property
    def loss_curves_path(self) -> Path:
        """The loss curves PNG, redrawn from the training history at every checkpoint."""
        return self.report / "loss_curves.png"

    @property
    def tensorboard(self) -> Path:
        """TensorBoard event files of ``fite train --tensorboard``."""
        return self.root / "tensorboard"

    def fit_dir(self, subject: str) -> Path:
        """Where ``fite fit`` keeps a fitted outfit's features and record; also the outfit's subject
        folder when ``fite fit`` built it from the scan (:mod:`fite.avatar.new_outfit`)."""
        return self.root / "fits" / subject

    def has_fit(self, subject: str) -> bool:
        """Whether ``fite fit`` has fitted ``subject`` into this run (its features are written)."""
        return (self.fit_dir(subject) / "features.pt").is_file()

    def animation_dir(self, subject: str) -> Path:
        """The default output folder of ``fite animate`` for ``subject``."""
        return self.outputs / f"animate-{subject}"

    @property
    def is_run(self) -> bool:
        return self.config_path.is_file()

    def has_checkpoints(self) -> bool:
        return io.latest_checkpoint(self.root) is not None

    @contextlib.contextmanager
    def holding(self, out: str | Path | None = None) -> Iterator[None]:
        """Lock the run (and record what is written) while a command writes into it, so a second process
        on it refuses; an ``out`` outside the run, or a folder that is not a run (the command's own loading
        then says why), is used without the lock. A run made by ``fite demo`` keeps its kind of manifest."""
        outside = out is not None and not Path(out).resolve().is_relative_to(self.root.resolve())
        if outside or not self.is_run:
            yield
            return
        with owned_folder(self.root, folder_kind(self.root) or RUN_KIND, legacy_marker="config.yaml"):
            yield


# ----------------------------------------------------------------------------------- subjects of a run
def subject_datas(paths: list[str], cfg: C.AvatarConfig, stand_in: bool, seed: int
                  ) -> tuple[list[Subject], list[MethodSubject]]:
    """The subjects at ``paths`` and their SubjectData (template points) for ``cfg``."""
    subjects = [Subject(p) for p in paths]
    names = [s.name for s in subjects]
    if len(set(names)) != len(names):
        raise DataError(f"--subjects: subject names must be unique; got {names}")
    if not uses_template(cfg):
        from fite.avatar.pop import build_pop_subject

        return subjects, [build_pop_subject(s.name, s.body, cfg) for s in subjects]
    datas = [io.subject_data(s.name, s.body, io.load_subject_template(s, cfg, stand_in=stand_in, seed=seed),
                             cfg, where=str(s.template_path)) for s in subjects]
    return subjects, datas


def training_poses(subject: Subject) -> torch.Tensor:
    """(T, J, 3) float32 poses of a subject's training frames."""
    poses = [read_frame(p, num_joints=subject.num_joints).pose for p in subject.frame_paths("train")]
    if not poses:
        raise DataError(f"{subject.root / 'train'}: no training frames for the novelty gate's reference")
    return torch.as_tensor(np.stack(poses), dtype=torch.float32).reshape(len(poses), -1, 3)


def attach_novelty(model: AvatarModel, feats: torch.Tensor, datas: list[SubjectData],
                   poses: list[torch.Tensor]) -> list[SubjectData]:
    """SubjectData with their novelty-gate references (unchanged when the gate is off)."""
    from fite.avatar.novelty import build_reference

    if not model.cfg.novelty_gate:
        return datas
    return [dataclasses.replace(sd, novelty=build_reference(model, feats[i], sd, poses[i],
                                                            max_frames=model.cfg.novelty_frames))
            for i, sd in enumerate(datas)]


def _with_run_reference(model: AvatarModel, g: torch.Tensor, sd: SubjectData, extra: dict) -> SubjectData:
    """A fitted outfit's SubjectData with its gate reference: the run's training poses seen through its
    own template (unchanged when the gate is off)."""
    if not model.cfg.novelty_gate:
        return sd
    poses = torch.cat([training_poses(Subject(p)) for p in extra["subjects"]])
    (sd,) = attach_novelty(model, g[None], [sd], [poses])
    return sd


# ----------------------------------------------------------------------------------- training
def _preview(run: RunFolder, subjects: list[MethodSubject]):
    def preview(step: int, out, batch) -> None:
        from fite.viz import contact_sheet, save_png

        imgs, labels = [], []
        for b, fr in enumerate(batch[:2]):
            x = out.x[b].detach().cpu().numpy()
            imgs += render_pair(x, out.n[b].detach().cpu().numpy(), fr.points.cpu().numpy(),
                                fr.normals.cpu().numpy(), size=192)
            labels += [f"{subjects[fr.subject_id].name} {fr.name} pred", "scan"]
        save_png(run.outputs / f"preview-step-{step:09d}.png",
                 contact_sheet(imgs, ncols=4, labels=labels, title=f"fite train step {step}"))
    return preview


def run_facts(subjects: list[str], *, preset: str, stand_in: bool, seed: int) -> dict:
    """What ``config.yaml`` records beside the avatar settings."""
    return {"fite_version": __version__, "preset": preset, "subjects": [str(Path(s).resolve()) for s in subjects],
            "stand_in": bool(stand_in), "seed": int(seed)}


def _inputs_line(cfg: C.AvatarConfig, datas: list) -> str:
    """What the method feeds its networks, for the start line of ``fite train``."""
    if uses_template(cfg):
        return f"method fite: {cfg.posmap_size}² posmaps, {cfg.num_points} points"
    uv = datas[0].uv
    return (f"method pop: {uv.input_size}² UV posmaps, {uv.num_points} points (valid pixels of the "
            f"{uv.query_size}² query grid, UV layout {uv.layout.source})")


def _save_uv_picture(run: RunFolder, sd) -> None:
    """``report/uv_layout.png``: the body's UV query grid coloured by rest position."""
    from fite.posmap.uv import uv_picture
    from fite.viz import contact_sheet, save_png

    uv = sd.uv
    save_png(run.report / "uv_layout.png", contact_sheet(
        [uv_picture(uv, size=max(512, uv.query_size))], ncols=1,
        labels=[f"{uv.layout.source}: {uv.num_points} valid pixels of {uv.query_size}²"]))


def train_run(run: RunFolder, cfg: C.AvatarConfig, facts: dict, *, resume: bool = False, fresh: bool = False,
              evaluate: int = 0, progress: bool = True, echo=print, dist_ctx=None,
              tensorboard: bool = False, device: torch.device | str = "cpu") -> dict:
    """Train (or, with ``resume``, continue) the avatar of ``run`` on ``facts["subjects"]``; writes the
    run's config, checkpoints, log, loss curves (``report/loss_curves.png``, redrawn at every
    checkpoint) and ``report/train.json``; returns that report. ``tensorboard`` also writes the log's
    scalars to ``tensorboard/`` (needs the ``tensorboard`` package). With ``dist_ctx`` (several ranks,
    :mod:`fite._util.distributed`) rank 0 alone holds the folder and writes. ``device`` trains it
    (:func:`fite.avatar.train.train_avatar`) and runs the evaluation."""
    main = dist_ctx is None or dist_ctx.is_main
    holding = owned_folder(run.root, RUN_KIND, legacy_marker="config.yaml", fresh=fresh) if main \
        else contextlib.nullcontext()
    with holding:
        if main:
            C.save_config(run.config_path, cfg, facts)
        if dist_ctx is not None:
            import torch.distributed as dist

            dist.barrier()  # rank 0 has cleared (--fresh) and locked the folder
        subjects, datas = subject_datas(facts["subjects"], cfg, facts["stand_in"], facts["seed"])
        frames = [f for i, s in enumerate(subjects) for f in load_frames(s, i, cfg, seed=facts["seed"])]
        ranks = f", {dist_ctx.world} ranks ({dist_ctx.backend})" if dist_ctx is not None else f", device {device}"
        if main:
            echo(f"fite train: {len(subjects)} subject(s), {len(frames)} frames, preset {facts['preset']}, "
                 f"{_inputs_line(cfg, datas)}{ranks}; run {run.root}")
            if not uses_template(cfg):
                _save_uv_picture(run, datas[0])
        t0 = time.perf_counter()
        state = train_avatar(datas, frames, cfg, run_dir=run.root, seed=facts["seed"], resume=resume,
                             progress=progress, preview=_preview(run, datas), dist_ctx=dist_ctx,
                             tensorboard=run.tensorboard if tensorboard else None,
                             on_checkpoint=lambda st: save_loss_curves(run.loss_curves_path, st.history),
                             device=device)
        secs = time.perf_counter() - t0
        total_secs = state.train_seconds if state.train_seconds > 0 else secs
        if not main:
            return {"steps": state.step, "train_seconds": round(total_secs, 1)}
        save_loss_curves(run.loss_curves_path, state.history)
        report = {"steps": state.step, "train_seconds": round(total_secs, 1),
                  "session_seconds": round(secs, 1),
                  "final_loss": state.history[-1][2] if state.history else None}
        if evaluate:
            from fite.avatar.evaluate import evaluate_run

            res = evaluate_run(run.root, split="test", max_frames=evaluate, progress=progress, device=device)
            report["test"] = {s.name: {"chamfer": s.mean("chamfer"), "chamfer_base": s.mean("chamfer_base")}
                              for s in res.subjects}
            echo(res.table)
        with atomic_write(run.report / "train.json", "w") as f:
            json.dump(report, f, indent=2)
        resumed = f" ({secs:.0f} s in this session)" if total_secs > secs + 1 else ""  # earlier sessions counted
        echo(f"fite train: {state.step} steps in {total_secs:.0f} s{resumed}; report in {run.report}")
        return report


# ----------------------------------------------------------------------------------- a trained run
def run_config(run_dir: str | Path, *, overrides: list[str] | None = None,
               allowed: tuple[str, ...] = C.INFERENCE_KEYS) -> tuple[C.AvatarConfig, dict]:
    """(config, run facts) of a trained run with ``overrides`` (``key=value``) applied; only the
    ``allowed`` settings (inference-only ones such as ``novelty_gate``) may change, the others are fixed
    by training."""
    cfg, extra = C.load_config(RunFolder(Path(run_dir)).config_path)
    for item in overrides or ():
        key = item.split("=", 1)[0].strip().removeprefix("avatar.")
        if key not in allowed:
            raise ConfigError(f"--set {item!r}: {key!r} is fixed by training; a trained run takes only "
                              f"{', '.join(allowed)}")
    return C.apply_sets(cfg, overrides), extra


def load_run(run_dir: str | Path, *, overrides: list[str] | None = None,
             allowed: tuple[str, ...] = C.INFERENCE_KEYS, device: torch.device | str = "cpu",
             ) -> tuple[C.AvatarConfig, dict, AvatarNetworks, torch.Tensor, list]:
    """(config, run facts, eval-mode model on ``device``, (S, C, N) features, SubjectData list) of a run,
    with :func:`run_config`'s ``overrides``. The features and subjects stay on the CPU: ``predict`` and
    ``fit_features`` take them to the model's device."""
    run = RunFolder(Path(run_dir))
    cfg, extra = run_config(run.root, overrides=overrides, allowed=allowed)
    ckpt = io.latest_checkpoint(run.root)
    if ckpt is None:
        raise DataError(f"{run.checkpoints}: no checkpoint; train the run first")
    blob = io.load_checkpoint(ckpt)
    model = make_model(cfg)
    io.load_model(model, blob, ckpt)
    model.eval().to(device)
    subjects, datas = subject_datas(extra["subjects"], cfg, extra["stand_in"], extra["seed"])
    if cfg.novelty_gate:
        datas = attach_novelty(model, blob["features"], datas, [training_poses(s) for s in subjects])
    return cfg, extra, model, blob["features"], datas


def find_subject(run: RunFolder, name: str, extra: dict, datas: list[MethodSubject], feats: torch.Tensor,
                 cfg: C.AvatarConfig, model: AvatarNetworks) -> tuple[MethodSubject, torch.Tensor, Subject]:
    """(SubjectData, features, Subject) of a trained subject of the run, or of one ``fite fit`` fitted."""
    names = [d.name for d in datas]
    if name in names:
        i = names.index(name)
        return datas[i], feats[i], Subject(extra["subjects"][i])
    fit_dir = run.fit_dir(name)
    if run.has_fit(name):
        info = json.loads((fit_dir / "fit.json").read_text())
        subj = Subject(info["subject"])
        _, (sd,) = subject_datas([info["subject"]], cfg, info["stand_in"], 0)
        g = torch.load(fit_dir / "features.pt", weights_only=True)
        return _with_run_reference(model, g, sd, extra), g, subj
    raise DataError(f"{run.root}: no subject {name!r}; trained: {', '.join(names)}; fitted: "
                    f"{', '.join(p.name for p in (run.root / 'fits').glob('*')) or 'none'}")


def test_motion(subject: Subject) -> tuple[torch.Tensor, torch.Tensor, float]:
    """(poses, translations, fps) of a subject's test frames, as a motion."""
    fr = [read_frame(p, num_joints=subject.num_joints) for p in subject.frame_paths("test")]
    if not fr:
        raise DataError(f"{subject.root / 'test'}: no test frames; pass --motion")
    return (torch.as_tensor(np.stack([f.pose for f in fr])).float(),
            torch.as_tensor(np.stack([f.transl for f in fr])).float(), 10.0)


@dataclass(frozen=True)
class FittedOutfit:
    """What :func:`fit_outfit` wrote and measured."""

    features: torch.Tensor
    data: SubjectData
    info: dict
    folder: Path


def fit_outfit(run: RunFolder, subject_path: Path, scan_path: Path, loaded, *, init: str | None = None,
               iterations: int | None = None, stand_in: bool = False, evaluate: int = 0,
               progress: bool = True, test_subject: Path | None = None,
               prepared: dict | None = None) -> FittedOutfit:
    """Fit a new outfit's features to one scan with the run's networks frozen (method §7.2); writes
    ``fits/<subject>/features.pt`` and ``fit.json``. ``loaded`` is :func:`load_run`'s result; ``evaluate``
    measures that many test frames of ``test_subject`` (default the subject itself); ``prepared`` (what
    :func:`fite.avatar.new_outfit.prepare_outfit` made) goes into ``fit.json``."""
    cfg, extra, model, feats, datas = loaded
    subj = Subject(subject_path)
    if subj.name in [d.name for d in datas]:
        raise DataError(f"--subject {subj.name}: already trained in {run.root}; fit a new outfit")
    tested = Subject(test_subject) if test_subject is not None else subj
    if evaluate and not tested.frame_paths("test"):  # before the fitting, not after it
        raise DataError(f"{tested.root / 'test'}: no test frames for --evaluate {evaluate}; score new scans "
                        f"with `fite evaluate {run.root} --subject {subj.name} --scans DIR`")
    _, (sd,) = subject_datas([str(subject_path.resolve())], cfg, stand_in, 0)
    scan = to_train_frame(read_frame(scan_path, needs=NEEDS["avatar"], num_joints=subj.num_joints), 0, cfg,
                          np.random.default_rng(0))
    mode = init or cfg.fit_init
    if uses_template(cfg):
        g0 = transfer_features(sd.points, datas, feats, mode=mode)
    else:
        from fite.avatar.pop import initial_feature_map

        g0 = initial_feature_map(feats, mode)
    t0 = time.perf_counter()
    res = fit_features(model, sd, scan, g0, cfg, iterations=iterations, progress=progress)
    out = run.fit_dir(subj.name)
    with atomic_write(out / "features.pt") as f:
        torch.save(res.g, f)
    sd = _with_run_reference(model, res.g, sd, extra)
    info = {"subject": str(subject_path.resolve()), "scan": str(Path(scan_path).resolve()), "init": mode,
            "stand_in": bool(stand_in), "iterations": len(res.losses),
            "seconds": round(time.perf_counter() - t0, 1), "loss_first": res.losses[0],
            "loss_last": res.losses[-1], "s2m_last": res.s2m[-1]}
    if prepared is not None:
        info["prepared"] = prepared
    if evaluate:
        info["test_subject"] = str(tested.root.resolve())
        test = load_frames(tested, 0, dataclasses.replace(cfg, scan_points=0), split="test")  # whole scans, as fite evaluate
        info["test"] = evaluate_frames(model, res.g, sd, test, max_frames=evaluate)
    with atomic_write(out / "fit.json", "w") as f:
        json.dump(info, f, indent=2)
    return FittedOutfit(res.g, sd, info, out)
