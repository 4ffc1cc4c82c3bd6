"""The SNARF baseline as a run: ``fite train RUN --subjects … --method snarf``, one model per outfit.

``RUN/config.yaml`` holds ``method: snarf``, the :class:`SnarfConfig` (section ``snarf``) and the run
facts; each outfit trains in ``RUN/snarf/<subject>/`` (``checkpoints/step-*.pt``, ``log.jsonl``,
``loss.png``, ``canonical.ply`` and ``canonical.png``: the canonical occupancy's surface, and its
posed surface beside a training scan). Training resumes from the latest checkpoint of each outfit.
SNARF needs no skinning field and no template: it learns its own skinning (method §7.1).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fite.errors import ConfigError, MeshError, NonFiniteError
from fite.template.config import INIT_JOINTS, TemplateConfig
from fite.template.learned_skinning import SOFTMAX_MODES
from fite.template.snarf import SnarfSettings

log = logging.getLogger(__name__)

__all__ = ["SnarfConfig", "PRESETS", "RUN_KIND", "SnarfAvatar", "SnarfSubject", "canonical_cube",
           "train_snarf_subject", "train_snarf_run", "load_snarf_config", "load_snarf_model", "load_snarf_run"]

RUN_KIND = "snarf run"


@dataclass(frozen=True)
class SnarfConfig:
    """SNARF's settings; defaults are its published CAPE settings (method §7.1) where it publishes them."""

    # ---------------------------------------------------------------- occupancy network (stage 1's MLP)
    width: int = 256
    depth: int = 8
    skip_layer: int = 4
    cond_embed_dim: int = 8
    encoding: str = "fourier"
    """SNARF's CAPE network reads a positional encoding of 4 octaves (multires 4)."""
    fourier_octaves: int = 4
    # ---------------------------------------------------------------- learned skinning
    skin_width: int = 128
    skin_depth: int = 4
    skin_soft_blend: float = 20.0
    skin_softmax: str = "hierarchical"
    """SNARF's hierarchical softmax down the kinematic tree (J + 1 outputs), or ``flat`` (J outputs)."""
    leg_angle_deg: float = 30.0
    """SNARF's canonical pose: legs spread 30°."""
    # ---------------------------------------------------------------- sampling (SNARF CAPE)
    points_per_frame: int = 2000
    global_points_per_frame: int = 250
    local_sigma: float = 0.01
    global_box: str = "fixed"
    global_half_extent: float = 1.8
    global_scale: float = 2.0
    # ---------------------------------------------------------------- correspondences
    init_joints: tuple[str, ...] = INIT_JOINTS
    max_iterations: int = 50
    convergence: float = 1e-5
    divergence: float = 1.0
    # ---------------------------------------------------------------- training
    batch_size: int = 8
    steps: int = 100_000
    lr: float = 1e-3
    grad_clip: float = 0.1
    soft_blend: float = 5.0
    bootstrap_steps: int = 0
    """Steps with the bone-occupancy and weight bootstrap (0: one epoch, as SNARF)."""
    bone_occupancy: float = 1.0
    weight_prior: float = 10.0
    weight_prior_points: int = 2000
    checkpoint_every: int = 1000
    log_every: int = 50
    # ---------------------------------------------------------------- output
    posed_resolution: int = 256
    """Marching-cubes cells per axis of the posed-space grid of each evaluated pose."""
    posed_coarse_resolution: int = 32
    output_points: int = 50_000
    """Points sampled on each posed surface for the metrics."""

    @property
    def method(self) -> str:
        """The run's method, as AvatarConfig names it (``fite evaluate`` rows)."""
        return "snarf"

    @property
    def novelty_gate(self) -> bool:
        return False

    def template_config(self) -> TemplateConfig:
        """The stage-1 settings SNARF shares (network, sampling, Broyden, optimiser); no hand handling."""
        return TemplateConfig(
            width=self.width, depth=self.depth, skip_layer=self.skip_layer, cond_embed_dim=self.cond_embed_dim,
            encoding=self.encoding, fourier_octaves=self.fourier_octaves, points_per_frame=self.points_per_frame,
            global_points_per_frame=self.global_points_per_frame, local_sigma=self.local_sigma,
            global_box=self.global_box, global_half_extent=self.global_half_extent, global_scale=self.global_scale,
            init_joints=self.init_joints, max_iterations=self.max_iterations, convergence=self.convergence,
            divergence=self.divergence, batch_size=self.batch_size, steps=self.steps, lr=self.lr,
            grad_clip=self.grad_clip, soft_blend=self.soft_blend, hand_handling=False,
            resolution=self.posed_resolution, coarse_resolution=self.posed_coarse_resolution, mesh_resolution=None,
        ).validate()

    def settings(self) -> SnarfSettings:
        return SnarfSettings(skin_width=self.skin_width, skin_depth=self.skin_depth,
                             skin_soft_blend=self.skin_soft_blend, skin_softmax=self.skin_softmax,
                             leg_angle_deg=self.leg_angle_deg,
                             bootstrap_steps=self.bootstrap_steps, bone_occupancy=self.bone_occupancy,
                             weight_prior=self.weight_prior, weight_prior_points=self.weight_prior_points)

    def validate(self) -> SnarfConfig:
        """Raise ConfigError for inconsistent settings; returns self."""
        for name in ("skin_width", "skin_depth", "steps", "checkpoint_every", "log_every", "output_points",
                     "weight_prior_points"):
            if getattr(self, name) < 1:
                raise ConfigError(f"snarf.{name} {getattr(self, name)}: expected >= 1")
        if self.skin_softmax not in SOFTMAX_MODES:
            raise ConfigError(f"snarf.skin_softmax {self.skin_softmax!r}: expected one of {', '.join(SOFTMAX_MODES)}")
        if not 0 <= self.leg_angle_deg <= 45:
            raise ConfigError(f"snarf.leg_angle_deg {self.leg_angle_deg}: expected 0 to 45 degrees")
        try:
            self.template_config()
        except ConfigError as e:
            text = str(e).replace("template.resolution", "snarf.posed_resolution").replace(
                "coarse_resolution", "posed_coarse_resolution").replace("template.", "snarf.")
            raise ConfigError(text) from None
        return self


def paper() -> SnarfConfig:
    """SNARF's published CAPE settings (method §7.1): 2000 + 250 points at σ 0.01, ±1.8 m, 100k steps."""
    return SnarfConfig()


def cpu_small() -> SnarfConfig:
    """Hours per outfit on 2 CPU cores: a 6×128 occupancy network, batch 3 × (1000 + 125) points in the
    body-scaled box, 3000 steps, 128³ posed grids and 10 000 points per posed surface."""
    return dataclasses.replace(paper(), width=128, depth=6, skip_layer=3, batch_size=3, points_per_frame=1000,
                               global_points_per_frame=125, global_box="scaled", global_scale=1.2, steps=3000,
                               checkpoint_every=250, posed_resolution=128, output_points=10_000)


def demo() -> SnarfConfig:
    """The demo's size: as ``cpu-small`` with 600 steps (a short run: the surfaces stay coarse)."""
    return dataclasses.replace(cpu_small(), steps=600, checkpoint_every=200)


def tiny() -> SnarfConfig:
    """The CI smoke run: a 4×32 network, 2 × (200 + 25) points, 20 Broyden iterations, 30 steps, 32³ grids."""
    return dataclasses.replace(paper(), width=32, depth=4, skip_layer=2, fourier_octaves=2, skin_width=32,
                               skin_depth=3, batch_size=2, points_per_frame=200, global_points_per_frame=25,
                               local_sigma=0.02, global_box="scaled", global_scale=1.2, max_iterations=20,
                               steps=30, weight_prior_points=200, checkpoint_every=10, log_every=5,
                               posed_resolution=32, posed_coarse_resolution=16, output_points=2000)


PRESETS = {"tiny": tiny, "demo": demo, "cpu-small": cpu_small, "paper": paper}
"""The shared preset vocabulary (``fite._util.stage_args.PRESET_NAMES``)."""


def canonical_cube(body, leg_angle_deg: float) -> tuple[torch.Tensor, float]:
    """(centre, side) of SNARF's canonical cube: the canonical body's bbox centre and 1.3 × its largest
    extent (room for loose clothing)."""
    v = body.posed_vertices(body.canonical_pose(leg_angle_deg).double()).detach().double()
    lo, hi = v.min(0).values, v.max(0).values
    return ((lo + hi) / 2).float(), float(1.3 * (hi - lo).max())


def _picture(path: Path, run, body, tf, cfg: SnarfConfig) -> None:
    """``canonical.png``: the canonical surface (front, side) and the posed surface of the first frame
    beside its scan."""
    from fite.template.snarf import posed_mesh
    from fite.viz import contact_sheet, render_mesh, save_png
    from fite.viz.camera import parse_views

    front, side = parse_views("front,side")[:2]
    imgs, labels, missing = [], [], []
    canon = _canonical_mesh(run, body, cfg)
    if canon is not None:
        imgs += [render_mesh(canon.v, canon.f, front, size=256), render_mesh(canon.v, canon.f, side, size=256)]
        labels += ["SNARF canonical (front)", "(side)"]
    else:
        missing.append("canonical")
    fr = tf[0]
    lo, hi = fr.v.min(0), fr.v.max(0)
    span = float((hi - lo).max()) * 1.2
    try:
        posed = posed_mesh(run.model, fr.B, run.cond[:1], run.init_idx, run.cfg, (lo + hi) / 2 - span / 2, span,
                           resolution=min(cfg.posed_resolution, 64), coarse_resolution=16)
        imgs.append(render_mesh(posed.v, posed.f, front, size=256))
        labels.append(f"{fr.name} posed")
    except MeshError as e:  # a short run may have no posed surface yet
        log.info("SNARF posed surface of %s not extracted: %s", fr.name, e)
        missing.append("posed")
    imgs.append(render_mesh(fr.v, fr.f, front, size=256))
    labels.append(f"{fr.name} scan")
    title = "SNARF" + (f" (no {' or '.join(missing)} surface yet: the occupancy has no 0 crossing)" if missing else "")
    save_png(path, contact_sheet(imgs, ncols=4, labels=labels, title=title))


def _canonical_mesh(run, body, cfg: SnarfConfig):
    """The canonical occupancy's surface at the first frame's condition (None when it has none)."""
    from fite.template import extract as ex

    centre, side = run.model.occupancy.centre, run.side
    cond = run.cond[:1]

    def logit_fn(p: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return np.concatenate([run.model.occupancy(torch.from_numpy(p[s:s + 65536])[None].to(cond.device),
                                                       cond)[0].cpu().numpy() for s in range(0, len(p), 65536)])

    lower = (centre - side / 2).cpu().numpy()
    try:
        return ex.extract_levelset(logit_fn, lower, side, resolution=min(cfg.posed_resolution, 128),
                                   coarse_resolution=min(cfg.posed_coarse_resolution, 32))
    except MeshError as e:  # an untrained network may have no surface in the cube
        log.info("SNARF canonical surface not extracted: %s", e)
        return None


def train_snarf_subject(subject, cfg: SnarfConfig, out_dir: str | Path, *, seed: int = 0, resume: bool = False,
                        progress: bool = True, device: torch.device | str = "cpu") -> dict:
    """Train (or continue) one outfit's SNARF in ``out_dir`` from the subject's training scans, on
    ``device``; returns ``{"steps", "train_seconds", "final_loss"}``."""
    from tqdm import tqdm

    from fite._util.checkpoints import latest_checkpoint, read_checkpoint, save_checkpoint
    from fite._util.io import append_log_line, truncate_log
    from fite.data import NEEDS
    from fite.errors import DataError
    from fite.template.io import save_ply
    from fite.template.snarf import SnarfTraining, snarf_train_frames
    from fite.template.train import save_loss_curve

    out_dir = Path(out_dir)
    scans = list(subject.iter_frames("train", needs=NEEDS["template"]))
    if not scans:
        raise DataError(f"{subject.root / 'train'}: no training frames for SNARF")
    body, settings, tcfg = subject.body, cfg.settings(), cfg.template_config()
    tf, _ = snarf_train_frames(body, scans, settings)
    centre, side = canonical_cube(body, settings.leg_angle_deg)
    run = SnarfTraining.start(body, tf, tcfg, settings, centre=centre, side=side,
                              generator=torch.Generator().manual_seed(seed), device=device)
    ckpt = latest_checkpoint(out_dir) if resume else None
    if ckpt is not None:
        blob = read_checkpoint(ckpt)
        try:
            run.load(blob)
        except (KeyError, RuntimeError, TypeError, ValueError) as e:
            from fite._util.checkpoints import checkpoint_mismatch

            raise checkpoint_mismatch(ckpt, e, fits="these SNARF settings", otherwise="--fresh") from e
        losses = blob["losses"].tolist()
    else:
        losses = []
    out_dir.mkdir(parents=True, exist_ok=True)
    truncate_log(out_dir / "log.jsonl", run.step if ckpt is not None else -1)
    t0 = time.perf_counter()
    bar = tqdm(total=cfg.steps, initial=run.step, disable=not progress, desc=f"snarf {subject.name}")
    while run.step < cfg.steps:
        parts = run.step_once()
        if not np.isfinite(parts["loss"]):
            raise NonFiniteError(f"SNARF {subject.name}: loss {parts['loss']} at step {run.step}; resume "
                                 "from the last checkpoint with a lower lr (--set snarf.lr=...)")
        losses.append([run.step, parts["loss"], parts["occ"], parts["valid"]])
        bar.update(1)
        if run.step % cfg.log_every == 0 or run.step == cfg.steps:
            bar.set_postfix(loss=f"{parts['loss']:.4f}", valid=f"{parts['valid']:.2f}")
            append_log_line(out_dir / "log.jsonl", {"step": run.step, **parts})
        if run.step % cfg.checkpoint_every == 0 or run.step == cfg.steps:
            save_checkpoint(out_dir, {**run.state(), "losses": torch.tensor(losses, dtype=torch.float64),
                                      "config": str(dataclasses.asdict(cfg))})
            save_loss_curve(out_dir / "loss.png", losses)
    bar.close()
    secs = time.perf_counter() - t0
    canon = _canonical_mesh(run, body, cfg)
    if canon is not None:
        save_ply(out_dir / "canonical.ply", canon.v, canon.f)
    _picture(out_dir / "canonical.png", run, body, tf, cfg)
    return {"steps": run.step, "train_seconds": round(secs, 1), "final_loss": losses[-1][1] if losses else None}


def load_snarf_model(subject, cfg: SnarfConfig, out_dir: str | Path, *, device: torch.device | str = "cpu"):
    """The trained SNARF of one outfit (latest checkpoint of ``out_dir``) on ``device``, as a SnarfTraining
    in eval use."""
    from fite._util.checkpoints import latest_checkpoint, read_checkpoint
    from fite.errors import DataError
    from fite.template.snarf import SnarfTraining

    ckpt = latest_checkpoint(out_dir)
    if ckpt is None:
        raise DataError(f"{Path(out_dir) / 'checkpoints'}: no SNARF checkpoint; train the run first")
    body, settings = subject.body, cfg.settings()
    centre, side = canonical_cube(body, settings.leg_angle_deg)
    run = SnarfTraining.start(body, [], cfg.template_config(), settings, centre=centre, side=side,
                              generator=torch.Generator().manual_seed(0), device=device)
    run.load(read_checkpoint(ckpt))
    run.model.eval()
    return run


def load_snarf_config(path: Path) -> tuple[SnarfConfig, dict] | None:
    """(settings, facts) of a SNARF run's ``config.yaml``; None when the file is another method's."""
    from fite.template.implicit_runs import load_method_config

    return load_method_config(path, "snarf", SnarfConfig())


def train_snarf_run(root: Path, cfg: SnarfConfig, facts: dict, *, resume: bool = False, fresh: bool = False,
                    progress: bool = True, echo=print, device: torch.device | str = "cpu") -> dict:
    """Train every outfit of ``facts["subjects"]`` one after the other in ``root/snarf/<name>/``; writes
    ``config.yaml`` and ``report/train.json`` (steps and seconds per outfit) and returns that report."""
    from fite.template.implicit_runs import train_each_outfit

    return train_each_outfit(
        root, "snarf", RUN_KIND, cfg, facts, train_snarf_subject,
        lambda s: (f"SNARF of {s.name}, {cfg.steps} steps, batch {cfg.batch_size} × "
                   f"({cfg.points_per_frame} + {cfg.global_points_per_frame}) points"),
        lambda r: f"SNARF: {r['steps']} steps in {r['train_seconds']:.0f} s",
        resume=resume, fresh=fresh, progress=progress, echo=echo, device=device)


# ----------------------------------------------------------------------------------- a trained run
@dataclass(frozen=True)
class SnarfSubject:
    """One outfit as the evaluation sees a SNARF run: its body (the base output is the posed naked body,
    area samples with their normals, as POP's base is the body).

    Attributes:
        name: the outfit. body: its body. points: (N, 3) float32 rest-body samples (pictures, reports).
        faces: (N,) int64 face of each sample; bary: (N, 3) float32 its barycentric weights.
    """

    name: str
    body: object
    points: torch.Tensor
    faces: torch.Tensor
    bary: torch.Tensor
    novelty: None = None

    @classmethod
    def of(cls, name: str, body, num_points: int) -> SnarfSubject:
        from fite.geometry.sampling import sample_surface

        v, f = body.vertices.detach().double().cpu().numpy(), body.faces.cpu().numpy()
        s = sample_surface(v, f, num_points, rng=0)
        return cls(name, body, torch.from_numpy(s.points).float(), torch.from_numpy(s.face_idx).long(),
                   torch.from_numpy(s.bary).float())

    def to(self, device) -> SnarfSubject:
        return self  # SNARF's posed surfaces are found on the CPU

    def base(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The LBS-posed naked body at the samples and its face normals, (B, N, 3) each."""
        v = self.body.posed_vertices(pose.double()).float()  # (B, V, 3)
        corners = v[:, self.body.faces[self.faces]]  # (B, N, 3, 3)
        x = (corners * self.bary[None, :, :, None]).sum(2)
        n = torch.linalg.cross(corners[:, :, 1] - corners[:, :, 0], corners[:, :, 2] - corners[:, :, 0])
        return x, torch.nn.functional.normalize(n, dim=-1)


class SnarfAvatar:
    """A trained SNARF run's outfits for ``fite evaluate``: ``predict_poses`` gives each pose's posed
    surface (posed-space root finding on a grid, marching cubes, ``output_points`` area samples)."""

    def __init__(self, cfg: SnarfConfig, trained: dict) -> None:
        self.cfg = cfg
        self.trained = trained  # outfit name → SnarfTraining

    def predict_poses(self, sd: SnarfSubject, poses: torch.Tensor, transl: torch.Tensor, *,
                      base: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(T, J, 3) poses and (T, 3) translations → points and unit normals (T, N, 3), translated."""
        from fite.errors import DataError
        from fite.geometry.sampling import sample_surface
        from fite.template.correspondence import bone_transforms
        from fite.template.network import pose_condition
        from fite.template.snarf import posed_mesh

        if base:
            x, n = sd.base(poses.float())
            return x + transl[:, None].float(), n
        run, cfg = self.trained[sd.name], self.cfg
        xs, ns = [], []
        for pose, t in zip(poses.double(), transl.float(), strict=True):
            B = bone_transforms(sd.body, pose, run.canonical_pose).float()
            v = sd.body.posed_vertices(pose).detach().double().numpy()
            lo, hi = v.min(0), v.max(0)
            side = float((hi - lo).max()) * 1.3
            try:
                mesh = posed_mesh(run.model, B, pose_condition(pose[None]).float().to(run.cond.device),
                                  run.init_idx, run.cfg,
                                  (lo + hi) / 2 - side / 2, side, resolution=cfg.posed_resolution,
                                  coarse_resolution=cfg.posed_coarse_resolution)
            except MeshError as e:
                raise DataError(f"SNARF {sd.name}: no posed surface at this pose ({e}); train longer") from e
            s = sample_surface(mesh.v, mesh.f, cfg.output_points, rng=0)
            xs.append(torch.from_numpy(s.points).float() + t)
            ns.append(torch.from_numpy(s.normals).float())
        return torch.stack(xs), torch.stack(ns)


def load_snarf_run(root: Path, *, device: torch.device | str = "cpu"):
    """(settings, facts, SnarfAvatar, per-outfit features (None), SnarfSubjects) of a trained SNARF run with
    its networks on ``device``, in the shape ``fite.avatar.run.load_run`` gives for fite and POP."""
    from fite.data import Subject

    loaded = load_snarf_config(Path(root) / "config.yaml")
    if loaded is None:
        raise ConfigError(f"{root}: not a SNARF run")
    cfg, facts = loaded
    subjects = [Subject(p) for p in facts["subjects"]]
    trained = {s.name: load_snarf_model(s, cfg, Path(root) / "snarf" / s.name, device=device) for s in subjects}
    datas = [SnarfSubject.of(s.name, s.body, cfg.output_points) for s in subjects]
    return cfg, facts, SnarfAvatar(cfg, trained), [None] * len(subjects), datas
