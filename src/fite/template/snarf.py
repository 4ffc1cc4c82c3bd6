"""SNARF (Chen et al., ICCV 2021) on fite's data: a canonical occupancy and a *learned* forward skinning
field, trained jointly from posed scans (method §7.1).

Each step samples points around every batch frame's scan (the same sampler as stage 1, §3.3), finds
their canonical candidates through the learned skinning by multi-start Broyden with the implicit
gradient (:mod:`fite.template.learned_skinning`), aggregates the candidates' occupancy with the
softmax of stage 1 (§3.7) and takes the BCE against the scan's inside/outside labels; the gradient
reaches both networks. During the first ``bootstrap_steps`` SNARF's bootstrap losses are added:
points along the bones are occupied (λ ``bone_occupancy``) and the skinning weights at the canonical
body's vertices match the body's own (λ ``weight_prior``). The occupancy network is stage 1's
(:class:`fite.template.network.OccupancyNetwork`); there is no hand handling (FITE's addition) and the
canonical pose is SNARF's, legs spread by ``leg_angle_deg`` (30°).

Posed surfaces come from :func:`posed_logits`: every posed query point's candidates, the largest
valid logit (evaluation-mode aggregation), for marching cubes on a posed-space grid.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from fite.body import SkinnedBody, invert_transforms
from fite.template.config import TemplateConfig
from fite.template.correspondence import bone_transforms, init_joint_indices
from fite.template.learned_skinning import (
    SkinningNetwork,
    bone_points,
    differentiable_correspondences,
    weight_prior_loss,
)
from fite.template.network import OccupancyNetwork, pose_condition
from fite.template.pool import TrainFrame, sample_points
from fite.template.train import aggregate_logits, frame_order, max_logits

__all__ = ["SnarfSettings", "SnarfModel", "SnarfTraining", "snarf_frames", "snarf_train_frames", "snarf_step",
           "train_snarf", "posed_logits", "posed_mesh"]

NO_CANDIDATE_LOGIT = -16.0
"""Posed points without a converged candidate are outside (below the training clamp's ≈ −15.9)."""


@dataclass(frozen=True)
class SnarfSettings:
    """SNARF's own settings (the occupancy network and the sampling are stage 1's ``TemplateConfig``)."""

    skin_width: int = 128
    skin_depth: int = 4
    skin_soft_blend: float = 20.0
    skin_softmax: str = "hierarchical"
    """``hierarchical`` (SNARF: J + 1 outputs, a softmax down the kinematic tree) or ``flat`` (J outputs)."""
    leg_angle_deg: float = 30.0
    """SNARF's canonical pose: legs spread by this about the body's forward axis."""
    bootstrap_steps: int = 0
    """Steps with the bootstrap losses (SNARF: its first epoch; 0: one pass over the frames)."""
    bone_occupancy: float = 1.0
    weight_prior: float = 10.0
    bone_points_per_bone: int = 5
    weight_prior_points: int = 2000
    """Canonical body vertices drawn per step for the weight bootstrap."""


class SnarfModel(nn.Module):
    """The two networks trained together: ``occupancy`` (stage 1's MLP) and ``skinning``."""

    def __init__(self, parents: Tensor, cfg: TemplateConfig, settings: SnarfSettings, centre: Tensor,
                 side: float) -> None:
        super().__init__()
        num_joints = len(parents)
        self.occupancy = OccupancyNetwork(num_joints, cfg, centre=centre, side=side)
        tree = parents if settings.skin_softmax == "hierarchical" else None
        self.skinning = SkinningNetwork(num_joints, width=settings.skin_width, depth=settings.skin_depth,
                                        soft_blend=settings.skin_soft_blend, centre=centre, scale=2.0 / side,
                                        parents=tree)


def snarf_frames(body: SkinnedBody, frames: list[TrainFrame], settings: SnarfSettings) -> tuple[list[TrainFrame], Tensor]:
    """The training frames with their bone transforms relative to SNARF's canonical pose, and that pose."""
    cp = body.canonical_pose(settings.leg_angle_deg).to(torch.float64)
    out = [dataclasses.replace(fr, B=bone_transforms(body, fr.pose, cp).float()) for fr in frames]
    return out, cp


def _starts(x_d: Tensor, B: Tensor, init_idx: list[int]) -> Tensor:
    """(N, I, 3) Broyden starts: each init joint's inverse rigid transform of the posed points."""
    Binv = invert_transforms(B[init_idx].double()).to(x_d.dtype)  # (I, 4, 4)
    return torch.einsum("iab,nb->nia", Binv[:, :3, :3], x_d) + Binv[:, :3, 3]


def snarf_step(model: SnarfModel, frames: list[TrainFrame], items: list[int], cond: Tensor, init_idx: list[int],
               cfg: TemplateConfig, generator: torch.Generator, *, bootstrap: dict | None = None) -> tuple[Tensor, dict]:
    """One step's loss: the aggregated occupancy BCE of fresh samples of frames ``items`` (pose
    conditions ``cond`` (len(items), D)), plus the bootstrap terms when ``bootstrap`` is given
    (``bone_x``, ``weights_x``, ``weights``, ``lambda_bone``, ``lambda_weights``). The points are drawn and
    labelled on the CPU and solved on the device of the frames' transforms (the model's)."""
    xs, frame_of, owner, valid, labels, offset = [], [], [], [], [], 0
    dev = cond.device
    for b, k in enumerate(items):
        fr = frames[k]
        pts = sample_points(fr, cfg.points_per_frame, cfg.global_points_per_frame, cfg, generator)
        labels.append(torch.from_numpy(fr.occupancy.inside(pts.double().numpy())).float().to(dev))
        pts = pts.to(dev)
        n, I = len(pts), len(init_idx)  # noqa: E741
        x0 = _starts(pts, fr.B, init_idx).reshape(-1, 3)
        x_c, ok = differentiable_correspondences(model.skinning, pts.repeat_interleave(I, 0), fr.B, x0,
                                                 max_iterations=cfg.max_iterations, convergence=cfg.convergence,
                                                 divergence=cfg.divergence)
        xs.append(x_c)
        valid.append(ok)
        owner.append(torch.arange(n, device=dev).repeat_interleave(I) + offset)
        frame_of.append(torch.full((n * I,), b, dtype=torch.int64, device=dev))
        offset += n
    x_c, frame_of, owner, valid = torch.cat(xs), torch.cat(frame_of), torch.cat(owner), torch.cat(valid)
    logit = model.occupancy.flat(x_c, cond, frame_of)
    agg = aggregate_logits(logit, owner, valid, offset, cfg.soft_blend)
    occ = F.binary_cross_entropy_with_logits(agg, torch.cat(labels))
    parts = {"occ": float(occ.detach()), "valid": float(valid.float().mean())}
    loss = occ
    if bootstrap is not None:
        bx = bootstrap["bone_x"]
        bone_frames = torch.arange(len(items), device=dev).repeat_interleave(len(bx))
        bl = model.occupancy.flat(bx.repeat(len(items), 1), cond, bone_frames)
        bone = F.binary_cross_entropy_with_logits(bl, torch.ones_like(bl))
        wp = weight_prior_loss(model.skinning, bootstrap["weights_x"], bootstrap["weights"])
        loss = loss + bootstrap["lambda_bone"] * bone + bootstrap["lambda_weights"] * wp
        parts.update(bone=float(bone.detach()), weights=float(wp.detach()))
    parts["loss"] = float(loss.detach())
    return loss, parts


def snarf_train_frames(body: SkinnedBody, scans: list, settings: SnarfSettings,
                       *, accuracy: float = 1.0) -> tuple[list[TrainFrame], Tensor]:
    """Training frames from scan frames (``fite.data.ScanFrame`` with closed ``scan_v``/``scan_f``):
    translation removed, winding-number queries built once, bone transforms relative to SNARF's
    canonical pose (returned too). SNARF needs no skinning field."""
    from fite.geometry.occupancy import OccupancyQuery

    cp = body.canonical_pose(settings.leg_angle_deg).to(torch.float64)
    out = []
    for fr in scans:
        pose = torch.as_tensor(fr.pose, dtype=torch.float64).reshape(body.num_joints, 3)
        v = np.asarray(fr.scan_v, dtype=np.float64) - np.asarray(fr.transl, dtype=np.float64)
        f = np.asarray(fr.scan_f, dtype=np.int64)
        out.append(TrainFrame(v, f, pose, bone_transforms(body, pose, cp).float(),
                              OccupancyQuery(v, f, accuracy=accuracy), fr.name))
    return out, cp


@dataclass
class SnarfTraining:
    """SNARF's training state (networks, Adam, the draw generator, the step) and one step of it; a
    checkpoint of :meth:`state` restored by :meth:`load` continues the run exactly (fixed threads)."""

    model: SnarfModel
    optimiser: torch.optim.Optimizer
    frames: list[TrainFrame]
    canonical_pose: Tensor
    cfg: TemplateConfig
    settings: SnarfSettings
    init_idx: list[int]
    cond: Tensor
    bone_x: Tensor
    rest: Tensor
    body_weights: Tensor
    seed: int
    generator: torch.Generator
    side: float
    step: int = 0

    @classmethod
    def start(cls, body: SkinnedBody, frames: list[TrainFrame], cfg: TemplateConfig, settings: SnarfSettings, *,
              centre: Tensor, side: float, generator: torch.Generator,
              device: torch.device | str = "cpu") -> SnarfTraining:
        """Fresh networks for ``frames`` (whose B are relative to SNARF's canonical pose), initialised on
        the CPU and moved with every tensor a step reads to ``device``."""
        dev = torch.device(device)
        cp = body.canonical_pose(settings.leg_angle_deg).to(torch.float64)
        seed = int(torch.randint(2**31 - 1, (1,), generator=generator))
        torch.manual_seed(seed)
        model = SnarfModel(body.parents, cfg, settings, centre.float(), side).to(dev)
        frames = [dataclasses.replace(f, B=f.B.to(dev)) for f in frames]
        joints = body.kinematics(cp[None].to(body.vertices.dtype)).joints[0].detach().float()
        bone_x, _ = bone_points(joints, torch.as_tensor(body.parents), settings.bone_points_per_bone)
        cond = pose_condition(torch.stack([f.pose for f in frames])).float() if frames else \
            torch.zeros(0, 3 * (body.num_joints - 1))
        return cls(model, torch.optim.Adam(model.parameters(), lr=cfg.lr), frames, cp, cfg, settings,
                   init_joint_indices(body.joint_names, cfg.init_joints), cond.to(dev), bone_x.to(dev),
                   body.posed_vertices(cp).detach().float().to(dev), body.weights.detach().float().to(dev), seed,
                   torch.Generator().manual_seed(seed + 1), float(side))

    @property
    def bootstrap_steps(self) -> int:
        """SNARF's bootstrap losses run for ``settings.bootstrap_steps`` (0: one pass over the frames)."""
        return self.settings.bootstrap_steps or max(1, len(self.frames) // self.cfg.batch_size)

    def step_once(self) -> dict:
        """One optimiser step; returns its loss parts (``loss``, ``occ``, ``valid``, bootstrap terms)."""
        cfg, st = self.cfg, self.settings
        items = frame_order(len(self.frames), cfg.batch_size, self.step, self.seed)
        boot = None
        if self.step < self.bootstrap_steps:
            pick = torch.randint(len(self.rest), (st.weight_prior_points,), generator=self.generator).to(
                self.rest.device)
            boot = {"bone_x": self.bone_x, "weights_x": self.rest[pick], "weights": self.body_weights[pick],
                    "lambda_bone": st.bone_occupancy, "lambda_weights": st.weight_prior}
        loss, parts = snarf_step(self.model, self.frames, items, self.cond[torch.tensor(items, device=self.cond.device)],
                                 self.init_idx, cfg,
                                 self.generator, bootstrap=boot)
        self.optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
        self.optimiser.step()
        self.step += 1
        return parts

    def state(self) -> dict:
        """What a checkpoint holds: networks, Adam, the generator, the seed and the step."""
        return {"model": self.model.state_dict(), "optimiser": self.optimiser.state_dict(),
                "generator": self.generator.get_state(), "seed": self.seed, "step": self.step}

    def load(self, blob: dict) -> None:
        """Restore :meth:`state` in place."""
        self.model.load_state_dict(blob["model"])
        self.optimiser.load_state_dict(blob["optimiser"])
        self.generator.set_state(blob["generator"])
        self.seed, self.step = int(blob["seed"]), int(blob["step"])


def train_snarf(body: SkinnedBody, frames: list[TrainFrame], cfg: TemplateConfig, settings: SnarfSettings, *,
                centre: Tensor, side: float, generator: torch.Generator, progress: bool = False
                ) -> tuple[SnarfModel, Tensor, list]:
    """Train SNARF on prepared frames (``prepare_frames``; their B are replaced by SNARF's canonical
    frame). Returns the model, the canonical pose and the loss rows (step, loss, occ, valid share)."""
    from tqdm import tqdm

    tf, _ = snarf_frames(body, frames, settings)
    run = SnarfTraining.start(body, tf, cfg, settings, centre=centre, side=side, generator=generator)
    rows = []
    for _ in tqdm(range(cfg.steps), disable=not progress, desc="snarf"):
        parts = run.step_once()
        rows.append([run.step, parts["loss"], parts["occ"], parts["valid"]])
    return run.model, run.canonical_pose, rows


def posed_logits(model: SnarfModel, x_d: Tensor, B: Tensor, cond: Tensor, init_idx: list[int], cfg: TemplateConfig,
                 *, chunk: int = 20_000) -> np.ndarray:
    """Posed-space occupancy logits of (N, 3) points (no translation) under one frame's (J, 4, 4)
    transforms and (1, D) pose condition: the largest logit over each point's valid canonical
    candidates (−inf where none converged), for marching cubes in posed space."""
    out = []
    dev = cond.device  # the model's
    B = B.to(dev)
    with torch.no_grad():
        for s in range(0, len(x_d), chunk):
            x = x_d[s: s + chunk].float().to(dev)
            n, I = len(x), len(init_idx)  # noqa: E741
            x0 = _starts(x, B, init_idx).reshape(-1, 3)
            x_c, ok = differentiable_correspondences(model.skinning, x.repeat_interleave(I, 0), B, x0,
                                                     max_iterations=cfg.max_iterations,
                                                     convergence=cfg.convergence, divergence=cfg.divergence)
            frame = torch.zeros(len(x_c), dtype=torch.int64, device=dev)
            logit = model.occupancy.flat(x_c, cond, frame)
            out.append(max_logits(logit, torch.arange(n, device=dev).repeat_interleave(I), ok, n).cpu().numpy())
    return np.concatenate(out)


def posed_mesh(model: SnarfModel, B: Tensor, cond: Tensor, init_idx: list[int], cfg: TemplateConfig,
               lower: np.ndarray, side: float, *, resolution: int = 128, coarse_resolution: int = 32):
    """The posed surface of one frame: :func:`posed_logits` on a posed-space cube (``lower``, ``side``,
    no translation), refined coarse to fine and marching cubes (``fite.template.extract``); returns the
    ExtractedMesh (largest component, outward faces)."""
    from fite.template import extract as ex

    def logit_fn(p: np.ndarray) -> np.ndarray:
        v = posed_logits(model, torch.from_numpy(p), B, cond, init_idx, cfg)
        return np.where(np.isfinite(v), v, NO_CANDIDATE_LOGIT).astype(np.float32)

    return ex.extract_levelset(logit_fn, lower, side, resolution=resolution, coarse_resolution=coarse_resolution)
