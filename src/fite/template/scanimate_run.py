"""The SCANimate baseline as a run: ``fite train RUN --subjects … --method scanimate``, one model per outfit.

``RUN/config.yaml`` holds ``method: scanimate``, the :class:`ScanimateConfig` (section ``scanimate``) and
the run facts; each outfit trains in ``RUN/scanimate/<subject>/`` (``checkpoints/step-*.pt``,
``log.jsonl``, ``loss.png``, ``canonical.ply``, ``canonical.png`` and ``diagnostics.json``: the cycle
consistency of the trained skinning on the training scans and the posed surfaces' distance to them).
Training resumes from the latest checkpoint of each outfit. SCANimate needs no skinning field and no
template (method §7.3).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fite.errors import ConfigError, MeshError, NonFiniteError
from fite.template.scanimate import SCHEDULES, ScanimateSettings

log = logging.getLogger(__name__)

__all__ = ["ScanimateConfig", "PRESETS", "RUN_KIND", "ScanimateAvatar", "train_scanimate_subject",
           "train_scanimate_run", "load_scanimate_config", "load_scanimate_run"]

RUN_KIND = "scanimate run"


@dataclass(frozen=True)
class ScanimateConfig:
    """SCANimate's settings; defaults are its published configuration (method §7.3)."""

    # ---------------------------------------------------------------- networks
    skin_width: int = 256
    skin_depth: int = 3
    latent_dim: int = 64
    sdf_width: int = 512
    sdf_depth: int = 4
    sdf_skip: int = 3
    n_traverse: int = 4
    init_radius: float = 0.5
    """Radius of the initial SDF sphere (IGR's geometric init), in half-sides of the canonical cube."""
    leg_angle_deg: float = 30.0
    """The canonical pose: legs spread by this (SNARF's, so both implicit baselines share a canonical)."""
    remove_root: bool = True
    """Train and pose in the body's root frame, as SCANimate does: each scan turned back by its root
    rotation before the skinning nets see it, the posed surface turned forward again (False: world
    orientation, how runs without this key were trained)."""
    # ---------------------------------------------------------------- losses
    w_body: float = 10.0
    w_scan: float = 1.0
    w_cycle: float = 0.1
    w_latent: float = 0.01
    w_edge: float = 0.1
    w_sparsity: float = 1e-3
    w_surface: float = 1.0
    w_normal: float = 1.0
    w_eikonal: float = 0.1
    w_bbox: float = 10.0
    w_posemap: float = 1.0
    # ---------------------------------------------------------------- sampling
    scan_points: int = 5000
    body_points: int = 5000
    box_points: int = 2000
    edge_points: int = 5000
    boundary_points: int = 500
    sigma_body: float = 0.1
    scan_samples: int = 50_000
    """Area samples drawn once on each training scan (the per-step draws pick among them)."""
    # ---------------------------------------------------------------- training
    skin_epochs: int = 100
    cycle_epochs: int = 500
    sdf_epochs: int = 4000
    batch_size: int = 2
    lr: float = 4e-3
    lr_schedule: str = "published"
    """``published``: SCANimate's step decays (×0.1 at each phase's half and three quarters, the cycle phase
    continuing the skinning rate, the SDF phase also ×0.5 at a quarter) and its cycle weight ×10 at the
    cycle phase's decays; ``constant``: ``lr`` and ``w_cycle`` throughout."""
    grad_clip: float = 0.0
    """Gradient-norm clip (0: none, as published)."""
    checkpoint_every: int = 1000
    log_every: int = 50
    # ---------------------------------------------------------------- output
    resolution: int = 256
    """Marching-cubes cells per axis of the canonical cube of each evaluated pose."""
    coarse_resolution: int = 32
    output_points: int = 50_000

    @property
    def method(self) -> str:
        return "scanimate"

    @property
    def novelty_gate(self) -> bool:
        return False

    def settings(self) -> ScanimateSettings:
        names = {f.name for f in dataclasses.fields(ScanimateSettings)}
        return ScanimateSettings(**{k: v for k, v in dataclasses.asdict(self).items() if k in names})

    def steps_per_epoch(self, num_frames: int) -> int:
        """⌊frames / batch⌋ steps, at least 1, as ``fite.template.train.frame_order`` draws them."""
        return max(1, num_frames // self.batch_size)

    def phase_steps(self, num_frames: int) -> tuple[int, int, int]:
        """Steps of the three phases for ``num_frames`` training frames (epochs × :meth:`steps_per_epoch`)."""
        per_epoch = self.steps_per_epoch(num_frames)
        return self.skin_epochs * per_epoch, self.cycle_epochs * per_epoch, self.sdf_epochs * per_epoch

    def validate(self) -> ScanimateConfig:
        """Raise ConfigError for inconsistent settings; returns self."""
        for name in ("skin_width", "skin_depth", "latent_dim", "sdf_width", "sdf_depth", "batch_size",
                     "checkpoint_every", "log_every", "output_points", "scan_points", "body_points", "box_points",
                     "edge_points", "boundary_points", "scan_samples", "n_traverse"):
            if getattr(self, name) < 1:
                raise ConfigError(f"scanimate.{name} {getattr(self, name)}: expected >= 1")
        for name in ("skin_epochs", "cycle_epochs", "sdf_epochs"):
            if getattr(self, name) < 0:
                raise ConfigError(f"scanimate.{name} {getattr(self, name)}: expected >= 0")
        if self.sdf_epochs < 1:
            raise ConfigError("scanimate.sdf_epochs 0: the SDF phase needs at least one epoch")
        if not 1 <= self.sdf_skip < self.sdf_depth:
            raise ConfigError(f"scanimate.sdf_skip {self.sdf_skip}: expected 1 to sdf_depth - 1 ({self.sdf_depth - 1})")
        if not 0 <= self.leg_angle_deg <= 45:
            raise ConfigError(f"scanimate.leg_angle_deg {self.leg_angle_deg}: expected 0 to 45 degrees")
        if not self.lr > 0:
            raise ConfigError(f"scanimate.lr {self.lr}: expected > 0")
        if self.lr_schedule not in SCHEDULES:
            raise ConfigError(f"scanimate.lr_schedule {self.lr_schedule!r}: expected one of {', '.join(SCHEDULES)}")
        r, c = self.resolution, self.coarse_resolution
        if c < 4 or r < c or (r // c) & (r // c - 1) or r % c:
            raise ConfigError(f"scanimate.resolution {r} / coarse_resolution {c}: expected coarse >= 4 and "
                              "resolution = coarse × a power of two")
        return self


def paper() -> ScanimateConfig:
    """SCANimate's published configuration (method §7.3): 100 + 500 + 4000 epochs, batch 2, lr 4e-3."""
    return ScanimateConfig()


def cpu_small() -> ScanimateConfig:
    """About an hour per outfit on 2 CPU cores: 128-wide skinning nets, a 4×256 SDF, 2000 points per
    term, 40 + 40 + 40 epochs (the inverse skinning, which only its frame code tells the pose, learns
    slowest; an SDF step differentiates the spatial gradient and costs several skinning steps), 128³
    canonical grids and 10 000 points per posed surface. A constant rate: the published decays, made
    for 100 + 500 epochs, leave 40 + 40 epochs' cycle 2.5× worse (docs/baselines.md)."""
    return dataclasses.replace(paper(), skin_width=128, sdf_width=256, scan_points=2000, body_points=2000,
                               box_points=1000, edge_points=2000, skin_epochs=40, cycle_epochs=40, sdf_epochs=40,
                               checkpoint_every=250, resolution=128, output_points=10_000, lr_schedule="constant")


def demo() -> ScanimateConfig:
    """The demo's size: ``cpu-small`` with 15 + 15 + 15 epochs."""
    return dataclasses.replace(cpu_small(), skin_epochs=15, cycle_epochs=15, sdf_epochs=15, checkpoint_every=200)


def tiny() -> ScanimateConfig:
    """The CI smoke run: 32/128-wide networks, 300 points per term, 2 + 2 + 6 epochs, 32³ grids."""
    return dataclasses.replace(paper(), skin_width=32, latent_dim=8, sdf_width=128, scan_points=300,
                               body_points=300, box_points=200, edge_points=300, boundary_points=100,
                               scan_samples=3000, skin_epochs=2, cycle_epochs=2, sdf_epochs=6, checkpoint_every=5,
                               log_every=2, resolution=32, coarse_resolution=16, output_points=2000,
                               lr_schedule="constant")


PRESETS = {"tiny": tiny, "demo": demo, "cpu-small": cpu_small, "paper": paper}
"""The shared preset vocabulary (``fite._util.stage_args.PRESET_NAMES``)."""


def _start(body, frames, cfg: ScanimateConfig, *, seed: int, num_codes: int | None = None, device="cpu"):
    """A fresh ScanimateTraining on SNARF's canonical cube (the implicit baselines share it)."""
    from fite.template.scanimate import ScanimateTraining
    from fite.template.snarf_run import canonical_cube

    centre, side = canonical_cube(body, cfg.leg_angle_deg)
    n = len(frames) if num_codes is None else num_codes
    return ScanimateTraining.start(body, frames, cfg.settings(), centre=centre, side=side,
                                   phase_steps=cfg.phase_steps(n), batch_size=cfg.batch_size, lr=cfg.lr,
                                   grad_clip=cfg.grad_clip if cfg.grad_clip > 0 else math.inf,
                                   generator=torch.Generator().manual_seed(seed), num_codes=n,
                                   steps_per_epoch=cfg.steps_per_epoch(n), schedule=cfg.lr_schedule,
                                   device=device)


def _posed(run, body, pose: torch.Tensor, cfg: ScanimateConfig, *, resolution: int | None = None):
    """(canonical mesh, posed vertices) of one (J, 3) pose (no translation)."""
    from fite.template.correspondence import bone_transforms
    from fite.template.scanimate import pose_quaternions, posed_surface, root_free

    pose = pose.double()
    local, R, j0 = root_free(body, pose) if cfg.remove_root else (pose, None, None)
    B = bone_transforms(body, local, run.canonical_pose).float()
    lower = run.lower.cpu().numpy()
    res = resolution or cfg.resolution
    mesh, posed = posed_surface(run.model, B, pose_quaternions(pose), lower, run.side, resolution=res,
                                coarse_resolution=min(cfg.coarse_resolution, res))
    if R is not None:
        posed = (posed - j0.numpy()) @ R.numpy().T + j0.numpy()
    return mesh, posed


def diagnose(run, body, scans, frames, cfg: ScanimateConfig, *, count: int = 3) -> dict:
    """The trained model on its training scans: cycle consistency (every frame) and the posed surface's
    distance to the scan (``count`` frames, mm both ways)."""
    from fite.eval.metrics import point_metrics
    from fite.geometry.sampling import sample_surface
    from fite.template.scanimate import cycle_errors

    cyc = [cycle_errors(run.model, fr) for fr in run.frames]
    out = {"cycle_point_mean_mm": 1000 * float(np.mean([c["point_mean_m"] for c in cyc])),
           "cycle_point_p95_mm": 1000 * float(np.mean([c["point_p95_m"] for c in cyc])),
           "cycle_weights_l1": float(np.mean([c["weights_l1"] for c in cyc])), "surface": []}
    for k in np.unique(np.linspace(0, len(scans) - 1, min(count, len(scans))).round().astype(int)):
        sc, fr = scans[k], frames[k]
        try:
            mesh, posed = _posed(run, body, torch.as_tensor(sc.pose).reshape(-1, 3), cfg)
        except MeshError as e:
            out["surface"].append({"frame": fr.name, "error": str(e)})
            continue
        s = sample_surface(posed, mesh.f, 20_000, rng=0)
        m = point_metrics(s.points, s.normals, fr.points.cpu().numpy(), fr.normals.cpu().numpy())
        out["surface"].append({"frame": fr.name, "surface_to_scan_rms_mm": 1000 * math.sqrt(m.m2s),
                               "scan_to_surface_rms_mm": 1000 * math.sqrt(m.s2m)})
    return out


def _picture(path: Path, run, body, scans, frames, cfg: ScanimateConfig) -> None:
    """``canonical.png``: the canonical surface at the first frame's pose (front, side), the posed surface
    beside its scan."""
    from fite.viz import contact_sheet, render_mesh, save_png
    from fite.viz.camera import parse_views

    front, side = parse_views("front,side")[:2]
    fr, sc = frames[0], scans[0]
    imgs, labels = [], []
    try:
        mesh, posed = _posed(run, body, torch.as_tensor(sc.pose).reshape(-1, 3), cfg,
                             resolution=min(cfg.resolution, 128))
        imgs += [render_mesh(mesh.v, mesh.f, front, size=256), render_mesh(mesh.v, mesh.f, side, size=256),
                 render_mesh(posed, mesh.f, front, size=256)]
        labels += ["SCANimate canonical (front)", "(side)", f"{fr.name} posed"]
    except MeshError as e:
        log.info("SCANimate surface of %s not extracted: %s", fr.name, e)
    v = np.asarray(sc.scan_v) - np.asarray(sc.transl)
    imgs.append(render_mesh(v, np.asarray(sc.scan_f), front, size=256))
    labels.append(f"{fr.name} scan")
    save_png(path, contact_sheet(imgs, ncols=4, labels=labels, title="SCANimate"))


def _loss_curve(path: Path, losses: list) -> None:
    """``loss.png``: the weighted loss per step, one curve per phase (log scale)."""
    from fite._util.plots import loss_figure
    from fite.template.scanimate import PHASES

    t = np.asarray(losses, dtype=np.float64)
    with loss_figure(path, figsize=(6, 3.5)) as (ax,):
        for k, name in enumerate(PHASES):
            m = t[:, 2] == k
            if m.any():
                ax.plot(t[m, 0], np.maximum(t[m, 1], 1e-8), label=name, lw=0.8)
        ax.set_ylabel("weighted loss")
        ax.legend()
        ax.grid(alpha=0.3)


def train_scanimate_subject(subject, cfg: ScanimateConfig, out_dir: str | Path, *, seed: int = 0,
                            resume: bool = False, progress: bool = True, device: torch.device | str = "cpu") -> dict:
    """Train (or continue) one outfit's SCANimate in ``out_dir`` from the subject's training scans, on
    ``device``; returns ``{"steps", "phase_steps", "train_seconds", "final_loss", "diagnostics"}``."""
    from tqdm import tqdm

    from fite._util.checkpoints import (
        checkpoint_mismatch,
        latest_checkpoint,
        read_checkpoint,
        save_checkpoint,
    )
    from fite._util.io import append_log_line, atomic_write, truncate_log
    from fite.data import NEEDS
    from fite.errors import DataError
    from fite.template.io import save_ply
    from fite.template.scanimate import PHASES, scanimate_frames

    out_dir = Path(out_dir)
    scans = list(subject.iter_frames("train", needs=NEEDS["template"]))
    if not scans:
        raise DataError(f"{subject.root / 'train'}: no training frames for SCANimate")
    body = subject.body
    cp = body.canonical_pose(cfg.leg_angle_deg).to(torch.float64)
    frames = scanimate_frames(body, scans, cp, samples=cfg.scan_samples, seed=seed, remove_root=cfg.remove_root)
    run = _start(body, frames, cfg, seed=seed, device=device)
    ckpt = latest_checkpoint(out_dir) if resume else None
    losses: list = []
    if ckpt is not None:
        blob = read_checkpoint(ckpt)
        try:
            run.load(blob)
        except (KeyError, RuntimeError, TypeError, ValueError) as e:
            raise checkpoint_mismatch(ckpt, e, fits="these SCANimate settings", otherwise="--fresh") from e
        losses = blob["losses"].tolist()
    out_dir.mkdir(parents=True, exist_ok=True)
    truncate_log(out_dir / "log.jsonl", run.step if ckpt is not None else -1)
    total = run.total_steps
    t0 = time.perf_counter()
    bar = tqdm(total=total, initial=run.step, disable=not progress, desc=f"scanimate {subject.name}")
    while run.step < total:
        parts = run.step_once()
        if not np.isfinite(parts["loss"]):
            raise NonFiniteError(f"SCANimate {subject.name}: loss {parts['loss']} at step {run.step} "
                                 f"({parts['phase']} phase); resume from the last checkpoint with a lower lr "
                                 "(--set scanimate.lr=...)")
        losses.append([run.step, parts["loss"], PHASES.index(parts["phase"])])
        bar.update(1)
        if run.step % cfg.log_every == 0 or run.step == total:
            bar.set_postfix(phase=parts["phase"], loss=f"{parts['loss']:.4f}")
            append_log_line(out_dir / "log.jsonl", {"step": run.step, **parts})
        if run.step % cfg.checkpoint_every == 0 or run.step == total:
            save_checkpoint(out_dir, {**run.state(), "losses": torch.tensor(losses, dtype=torch.float64),
                                      "config": str(dataclasses.asdict(cfg))})
            _loss_curve(out_dir / "loss.png", losses)
    bar.close()
    secs = time.perf_counter() - t0
    run.model.eval()
    diag = diagnose(run, body, scans, frames, cfg)
    with atomic_write(out_dir / "diagnostics.json", "w") as f:
        json.dump(diag, f, indent=2)
    try:
        mesh, _ = _posed(run, body, cp.float(), cfg)
        save_ply(out_dir / "canonical.ply", mesh.v, mesh.f)
    except MeshError as e:
        log.info("SCANimate canonical surface of %s not extracted: %s", subject.name, e)
    _picture(out_dir / "canonical.png", run, body, scans, frames, cfg)
    return {"steps": run.step, "phase_steps": list(run.phase_steps), "train_seconds": round(secs, 1),
            "final_loss": losses[-1][1] if losses else None, "diagnostics": diag}


def load_scanimate_model(subject, cfg: ScanimateConfig, out_dir: str | Path, *, device: torch.device | str = "cpu"):
    """The trained SCANimate of one outfit (latest checkpoint of ``out_dir``) on ``device``, in eval mode."""
    from fite._util.checkpoints import latest_checkpoint, read_checkpoint
    from fite.errors import DataError

    ckpt = latest_checkpoint(out_dir)
    if ckpt is None:
        raise DataError(f"{Path(out_dir) / 'checkpoints'}: no SCANimate checkpoint; train the run first")
    blob = read_checkpoint(ckpt)
    num_codes = int(blob["model"]["codes.weight"].shape[0])
    run = _start(subject.body, [], cfg, seed=0, num_codes=num_codes, device=device)
    run.load(blob)
    run.model.eval()
    return run


def load_scanimate_config(path: Path) -> tuple[ScanimateConfig, dict] | None:
    """(settings, facts) of a SCANimate run's ``config.yaml``; None when the file is another method's. A
    run written before ``remove_root`` and ``lr_schedule`` existed was trained in world orientation at a
    constant rate, so those are the values its missing keys take."""
    from fite.template.implicit_runs import load_method_config

    return load_method_config(path, "scanimate", ScanimateConfig(remove_root=False, lr_schedule="constant"))


def train_scanimate_run(root: Path, cfg: ScanimateConfig, facts: dict, *, resume: bool = False,
                        fresh: bool = False, progress: bool = True, echo=print,
                        device: torch.device | str = "cpu") -> dict:
    """Train every outfit of ``facts["subjects"]`` in ``root/scanimate/<name>/``; writes ``config.yaml`` and
    ``report/train.json`` (steps, seconds and diagnostics per outfit) and returns that report."""
    from fite.template.implicit_runs import train_each_outfit

    return train_each_outfit(
        root, "scanimate", RUN_KIND, cfg, facts, train_scanimate_subject,
        lambda s: (f"SCANimate of {s.name}, {cfg.skin_epochs} + {cfg.cycle_epochs} + {cfg.sdf_epochs} epochs, "
                   f"batch {cfg.batch_size}"),
        lambda r: (f"SCANimate: {r['steps']} steps in {r['train_seconds']:.0f} s; cycle error "
                   f"{r['diagnostics']['cycle_point_mean_mm']:.2f} mm"),
        resume=resume, fresh=fresh, progress=progress, echo=echo, device=device)


class ScanimateAvatar:
    """A trained SCANimate run's outfits for ``fite evaluate`` and ``fite animate``: ``predict_poses``
    gives each pose's posed surface (canonical marching cubes, forward skinning, area samples)."""

    def __init__(self, cfg: ScanimateConfig, trained: dict) -> None:
        self.cfg = cfg
        self.trained = trained  # outfit name → ScanimateTraining

    def predict_poses(self, sd, poses: torch.Tensor, transl: torch.Tensor, *,
                      base: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(T, J, 3) poses and (T, 3) translations → points and unit normals (T, N, 3), translated."""
        from fite.errors import DataError
        from fite.geometry.sampling import sample_surface

        if base:
            x, n = sd.base(poses.float())
            return x + transl[:, None].float(), n
        run, cfg = self.trained[sd.name], self.cfg
        xs, ns = [], []
        for pose, t in zip(poses.double(), transl.float(), strict=True):
            try:
                mesh, posed = _posed(run, sd.body, pose, cfg)
            except MeshError as e:
                raise DataError(f"SCANimate {sd.name}: no surface at this pose ({e}); train longer") from e
            s = sample_surface(posed, mesh.f, cfg.output_points, rng=0)
            xs.append(torch.from_numpy(s.points).float() + t)
            ns.append(torch.from_numpy(s.normals).float())
        return torch.stack(xs), torch.stack(ns)


def load_scanimate_run(root: Path, *, device: torch.device | str = "cpu"):
    """(settings, facts, ScanimateAvatar, per-outfit features (None), body-based subjects) of a trained
    SCANimate run, in the shape ``fite.avatar.run.load_run`` gives for fite and POP."""
    from fite.data import Subject
    from fite.template.snarf_run import SnarfSubject

    loaded = load_scanimate_config(Path(root) / "config.yaml")
    if loaded is None:
        raise ConfigError(f"{root}: not a SCANimate run")
    cfg, facts = loaded
    subjects = [Subject(p) for p in facts["subjects"]]
    trained = {s.name: load_scanimate_model(s, cfg, Path(root) / "scanimate" / s.name, device=device)
               for s in subjects}
    datas = [SnarfSubject.of(s.name, s.body, cfg.output_points) for s in subjects]
    return cfg, facts, ScanimateAvatar(cfg, trained), [None] * len(subjects), datas
