"""The Python API: a trained run as an object (animate, export, evaluate), bodies and subjects.

``fite.load_run(path)`` is what ``fite animate``, ``fite evaluate`` and ``fite fit`` do, without the
command line: ``fite animate`` calls :meth:`Run.export`; the others call the functions these methods call
(:func:`fite.avatar.evaluate.evaluate_runs`, :func:`fite.avatar.new_outfit.prepare_outfit`,
:func:`fite.avatar.run.fit_outfit`). Tensors stay inside; what comes out is numpy arrays and file paths.

    import fite
    run = fite.load_run("runs/demo")
    anim = run.animate("skirt", "walk", frames=8)        # (8, N, 3) points and normals
    files = run.export("skirt", "out/", motion="squat", formats="npz")
    res = run.evaluate("test", frames=2, poisson_depth=8)
    print(res.table)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fite.data.subject import Subject
from fite.errors import ConfigError

if TYPE_CHECKING:
    import torch

    from fite.avatar.animate import AnimationFiles
    from fite.avatar.evaluate import EvaluationResult
    from fite.avatar.run import FittedOutfit
    from fite.body.skinned_body import SkinnedBody

__all__ = ["Run", "Animation", "Motion", "load_run", "load_body", "Subject", "settings_to_sets"]

def settings_to_sets(settings: Mapping[str, Any] | Sequence[str] | None) -> list[str]:
    """``{"novelty_gate": False, ...}`` as the ``key=value`` items ``--set`` takes (booleans lower case,
    sequences comma-joined), so the API and the command line change a run's settings the same way;
    ``key=value`` items pass through."""
    if settings is not None and not isinstance(settings, Mapping):
        return [str(s) for s in settings]
    items = []
    for key, value in (settings or {}).items():
        text = ",".join(map(str, value)) if isinstance(value, list | tuple) else value
        items.append(f"{key}={str(text).lower() if isinstance(value, bool) else text}")
    return items


@dataclass(frozen=True)
class Animation:
    """An animated subject in memory: F posed frames of N points, metres, the scan frame.

    Attributes:
        subject: the subject's name. points, normals: (F, N, 3) float32. poses: (F, J, 3) axis-angle.
        transl: (F, 3). fps: frames per second of the motion. frames: (F,) each frame's index in the motion.
    """

    subject: str
    points: np.ndarray
    normals: np.ndarray
    poses: np.ndarray
    transl: np.ndarray
    fps: float
    frames: np.ndarray


@dataclass(frozen=True)
class Motion:
    """Poses of one subject's body: (F, J, 3) axis-angle ``poses`` and (F, 3) ``transl`` tensors, the
    motion's ``fps`` and ``frames`` (F,), the index of each kept frame in the motion."""

    poses: torch.Tensor
    transl: torch.Tensor
    fps: float
    frames: np.ndarray


class Run:
    """A trained run folder (``runs/<name>``), loaded once: its settings, networks and subjects.

    ``settings`` changes what a trained run allows to change (``fite.avatar.config.INFERENCE_KEYS``,
    e.g. ``{"output_normals": "template"}`` or ``["output_normals=template"]``), as ``--set`` does on the
    command line. ``device`` (``auto|cpu|cuda[:i]``, as ``--device``) is where the networks run.
    """

    def __init__(self, path: str | Path, *, settings: Mapping[str, Any] | Sequence[str] | None = None,
                 device: str | torch.device = "auto") -> None:
        from fite.avatar.run import RunFolder, load_run
        from fite.runtime import resolve_device
        from fite.template.implicit_runs import implicit_method, run_method

        self.folder = RunFolder(Path(path))
        self.sets = settings_to_sets(settings)
        self.device = resolve_device(device)
        implicit = run_method(self.folder.root)
        if implicit is not None:  # SNARF or SCANimate: one model per outfit, its own posed surfaces
            method = implicit_method(implicit)
            if self.sets:
                raise ConfigError(f"{self.folder.root}: a {method.label} run takes no inference settings "
                                  f"({self.sets[0]})")
            self.config, self.facts, self.model, self._features, self._datas = method.load_run(
                self.folder.root, device=self.device)
        else:
            self.config, self.facts, self.model, self._features, self._datas = load_run(
                self.folder.root, overrides=self.sets, device=self.device)
        self._subject_cache: dict[str, tuple] = {}

    def __repr__(self) -> str:
        return (f"Run({str(self.path)!r}, method={self.method!r}, subjects={self.subjects}, "
                f"fitted={self.fitted})")

    @property
    def path(self) -> Path:
        return self.folder.root

    @property
    def method(self) -> str:
        return self.config.method

    @property
    def subjects(self) -> list[str]:
        """The trained subjects' names, in training order."""
        return [d.name for d in self._datas]

    @property
    def fitted(self) -> list[str]:
        """Outfits ``fite fit`` fitted into this run."""
        fits = self.path / "fits"
        return sorted(p.name for p in fits.glob("*") if (p / "features.pt").is_file()) if fits.is_dir() else []

    def resolve(self, name: str) -> tuple:
        """(SubjectData, features, Subject) of a trained or fitted subject, loaded once: what
        ``fite.avatar.animate.predict`` takes with the run's ``model``."""
        from fite.avatar.run import find_subject

        if name not in self._subject_cache:
            self._subject_cache[name] = find_subject(self.folder, name, self.facts, self._datas,
                                                     self._features, self.config, self.model)
        return self._subject_cache[name]

    def subject(self, name: str) -> Subject:
        """The data folder of a trained or fitted subject."""
        return self.resolve(name)[2]

    def motion(self, subject: str, motion: Any = None, *, frames: int | None = None) -> Motion:
        """``motion`` on the subject's body: None (the subject's test frames), a procedural name, a BVH or
        motion npz file, a ``MotionSequence``, or ``(poses, translations)`` arrays; ``frames`` keeps that
        many evenly spaced frames."""
        import torch

        from fite.avatar.run import test_motion
        from fite.motion import MotionSequence, resolve_motion

        subj = self.subject(subject)
        if motion is None:
            poses, transl, fps = test_motion(subj)
        elif isinstance(motion, MotionSequence):
            poses, transl, fps = motion.poses.float(), motion.transl.float(), motion.fps
        elif isinstance(motion, tuple):
            poses, transl = (torch.as_tensor(np.asarray(m), dtype=torch.float32) for m in motion)
            if poses.ndim != 3 or transl.shape != (len(poses), 3):
                raise ConfigError(f"motion: poses {tuple(poses.shape)} and translations {tuple(transl.shape)}; "
                                  "expected (T, J, 3) and (T, 3)")
            fps = 30.0
        else:
            seq = resolve_motion(str(motion), subj.body, fps=30.0)
            poses, transl, fps = seq.poses.float(), seq.transl.float(), seq.fps
        idx = np.arange(len(poses))
        if frames:
            idx = np.linspace(0, len(poses) - 1, min(frames, len(poses))).round().astype(int)
            poses, transl = poses[idx], transl[idx]
        return Motion(poses, transl, float(fps), idx)

    def animate(self, subject: str, motion: Any = None, *, frames: int | None = None,
                base: bool = False) -> Animation:
        """The subject's posed points and normals for ``motion``, in memory; ``base`` gives the LBS-posed
        template instead (what the avatar corrects)."""
        from fite.avatar.animate import predict

        sd, g, _ = self.resolve(subject)
        m = self.motion(subject, motion, frames=frames)
        pred = predict(self.model, g, sd, m.poses, m.transl, base=base)
        return Animation(subject, pred.x.numpy(), pred.n.numpy(), m.poses.numpy(), m.transl.numpy(), m.fps,
                         m.frames)

    def export(self, subject: str, out: str | Path, *, motion: Any = None, frames: int | None = None,
               formats: str | Sequence[str] = ("ply",), meshes: str | Sequence[str] | None = None,
               gif: bool = False, progress: bool = False) -> AnimationFiles:
        """Write the animation (what ``fite animate`` does): PLY frames and/or one ``animation.npz``, Poisson
        meshes (``ply``, ``obj``, ``glb``) and a GIF, into ``out``; an ``out`` inside the run is written
        under the run's lock, as every command that writes into a run does."""
        from fite.avatar.animate import animate_sequence

        sd, g, _ = self.resolve(subject)
        m = self.motion(subject, motion, frames=frames)
        with self.folder.holding(Path(out)):
            return animate_sequence(self.model, g, sd, m.poses, m.transl, Path(out), formats=formats,
                                    meshes=meshes, gif=gif, fps=min(m.fps, 30.0), motion_fps=m.fps,
                                    frame_ids=m.frames, progress=progress)

    def evaluate(self, split: str = "test", *, subject: str | None = None, scans: str | Path | None = None,
                 frames: int | None = None, poisson_depth: int = 9, samples: int = 200_000,
                 minimal_body: bool = False, out: str | Path | None = None, workers: int = 1, seed: int = 0,
                 progress: bool = False) -> EvaluationResult:
        """Paper-protocol metrics (``fite evaluate``) of the run's subjects on ``split``, or of one
        ``subject`` on a folder of new ``scans``: the table, per-frame values and the written report files
        (``out``, default the run's ``report/``)."""
        from fite.avatar.evaluate import evaluate_runs

        report = Path(out) if out is not None else self.folder.report
        with self.folder.holding(report):
            return evaluate_runs([self.path], split=split, max_frames=frames, poisson_depth=poisson_depth,
                                 num_samples=samples, out_dir=out, seed=seed, minimal_body=minimal_body,
                                 progress=progress, overrides=self.sets, workers=workers, subject=subject,
                                 scans=scans, device=self.device)

    def fit(self, scan: str | Path, *, subject: str | Path | None = None, name: str | None = None,
            body: str | Path | None = None, template_preset: str | None = None, init: str | None = None,
            iterations: int | None = None, stand_in: bool = False, evaluate: int = 0, seed: int = 0,
            progress: bool = False) -> FittedOutfit:
        """Fit a new outfit from one scan (``fite fit``): fite builds the subject folder it needs (body,
        the run's skinning field when the body matches, a stage-1 template from the scan) unless
        ``subject`` names one, then fits its features with the networks frozen. The outfit is then one of
        :attr:`fitted`, animated and evaluated like a trained one."""
        from fite.avatar.new_outfit import default_preset, prepare_outfit
        from fite.avatar.run import fit_outfit

        tpreset = template_preset or default_preset(self.facts)
        loaded = (self.config, self.facts, self.model, self._features, self._datas)
        with self.folder.holding():
            prep = prepare_outfit(self.folder, scan, cfg=self.config, extra=self.facts, subject=subject,
                                  name=name, body=body, template_preset=tpreset, stand_in=stand_in, seed=seed,
                                  progress=progress, device=self.device)
            res = fit_outfit(self.folder, prep.subject, prep.scan, loaded, init=init, iterations=iterations,
                             stand_in=stand_in, evaluate=evaluate, progress=progress, test_subject=prep.source,
                             prepared=prep.record())
        self._subject_cache.pop(res.data.name, None)
        return res


def load_run(path: str | Path, *, settings: Mapping[str, Any] | Sequence[str] | None = None,
             device: str | torch.device = "auto") -> Run:
    """A trained run folder as a :class:`Run` (its latest checkpoint); ``settings`` as ``--set``, ``device``
    as ``--device``."""
    return Run(path, settings=settings, device=device)


def load_body(source: str | Path | None = None, *, progress: bool = False, **phenotype: float) -> SkinnedBody:
    """A body: None or ``"anny"`` builds the embedded Anny body (``phenotype`` values such as
    ``height=0.6``; cached after the first build), a ``body.npz`` loads it, an SMPL-family model file
    (``.pkl``/``.npz`` with ``shapedirs``) builds its mean shape."""
    from fite.body.anny import build_anny
    from fite.body.skinned_body import SkinnedBody

    if source is None or str(source) == "anny":
        return build_anny(**phenotype, progress=progress).body
    if phenotype:
        raise ConfigError(f"load_body({str(source)!r}): phenotype values {sorted(phenotype)} apply to the "
                          "Anny body only")
    path = Path(source)
    if path.suffix == ".pkl":
        from fite.body.smpl import load_smpl_body

        return load_smpl_body(path)
    if path.suffix == ".npz":
        from fite._util.io import load_npz

        if "shapedirs" in load_npz(path):
            from fite.body.smpl import load_smpl_body

            return load_smpl_body(path)
    return SkinnedBody.load(path)
