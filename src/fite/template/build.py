"""Stage 1 entry: ``build_template`` trains the canonical occupancy and extracts the template (§3)."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from fite._util.checkpoints import latest_checkpoint
from fite._util.distributed import local_slice, mean_across
from fite._util.io import append_log_line, truncate_log
from fite._util.tensorboard import ScalarLog
from fite.body import SkinnedBody, axis_angle_to_matrix, geodesic_angle
from fite.data import ScanFrame
from fite.geometry.mesh import vertex_normals
from fite.geometry.occupancy import OccupancyQuery
from fite.skinning import SkinningField
from fite.template import extract as ex
from fite.template import train as tr
from fite.template.body_prior import BodyPrior
from fite.template.config import TemplateConfig
from fite.template.correspondence import FieldSampler, bone_transforms, init_joint_indices
from fite.template.hands import HandRegions, hand_regions, hand_samples
from fite.template.network import (
    OccupancyNetwork,
    make_optimiser,
    pose_condition,
    resolve_precision,
)
from fite.template.pool import TrainFrame, batch_to, build_pool, draw_batch, per_step_batch

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TemplateResult:
    """The canonical template (published npz keys) and what was measured making it.

    Attributes:
        verts_mesh: (V, 3) float64; faces_mesh: (F, 3) int64; weights_mesh: (V, J) float32.
        verts_downsampled: (N, 3) float32; normals_downsampled: (N, 3) float64;
        weights_downsampled: (N, J) float32 — farthest-point samples of the mesh vertices.
        extraction_frame: name of the least-posed training frame whose conditioning was used.
        model: the trained network (CPU).
        stats: timings (s) and counts.
    """

    verts_mesh: np.ndarray
    faces_mesh: np.ndarray
    weights_mesh: np.ndarray
    verts_downsampled: np.ndarray
    normals_downsampled: np.ndarray
    weights_downsampled: np.ndarray
    extraction_frame: str
    model: OccupancyNetwork
    stats: dict


def least_posed(poses: Tensor, canonical_pose: Tensor) -> int:
    """Index of the pose with the smallest summed geodesic angle to θ_c over non-root joints."""
    R = axis_angle_to_matrix(poses[:, 1:].double())
    Rc = axis_angle_to_matrix(canonical_pose[1:].double())
    return int(geodesic_angle(R, Rc.expand_as(R)).sum(1).argmin())


def prepare_frames(body: SkinnedBody, field: SkinningField, frames: list[ScanFrame],
                   cfg: TemplateConfig) -> list[TrainFrame]:
    """Scans minus translation, bone transforms and winding-number queries (built once)."""
    out = []
    for fr in frames:
        pose = torch.as_tensor(fr.pose, dtype=torch.float64).reshape(body.num_joints, 3)
        v = np.asarray(fr.scan_v, dtype=np.float64) - np.asarray(fr.transl, dtype=np.float64)
        f = np.asarray(fr.scan_f, dtype=np.int64)
        B = bone_transforms(body, pose, field.canonical_pose.to(torch.float64)).float()
        occ = OccupancyQuery(v, f, accuracy=cfg.occupancy_accuracy)
        out.append(TrainFrame(v, f, pose, B, occ, fr.name))
    return out


def build_template(
    body: SkinnedBody,
    field: SkinningField,
    frames: list[ScanFrame],
    cfg: TemplateConfig,
    *,
    out_dir: str | Path,
    generator: torch.Generator,
    progress: bool = False,
    resume: bool = True,
    dist_ctx=None,
    tensorboard: str | Path | None = None,
    device: torch.device | str = "cpu",
) -> TemplateResult | None:
    """Train the occupancy network through the fixed field and extract the template (method §3).

    Args:
        body: the subject's body; field: its skinning field (same body hash).
        frames: training frames with closed scan meshes (world space).
        cfg: stage settings.
        out_dir: where checkpoints, ``log.jsonl`` and ``loss.png`` (redrawn at every checkpoint) go.
        generator: seeds everything random (pool, steps, hands, init).
        progress: tqdm bar.
        resume: continue from the latest checkpoint in ``out_dir`` if there is one.
        dist_ctx: the process group when several ranks train this one template
            (:mod:`fite._util.distributed`): each takes its share of the step's frames with its own
            seeded draw, DDP averages the gradients, rank 0 alone writes and extracts (the others
            return None).
        tensorboard: also write every ``log.jsonl`` line as TensorBoard scalars into this folder
            (needs the ``tensorboard`` package; :class:`fite._util.tensorboard.ScalarLog`).
        device: where the network trains and the Broyden searches run (the winding-number labels,
            the draws and the pools stay on the CPU; a step's batch is copied over from pinned memory).
    """
    from tqdm import tqdm

    cfg = cfg.validate()
    dev = torch.device(device)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stats: dict = {}
    t0 = tr.timer()
    cp = field.canonical_pose.to(torch.float64)
    tf = prepare_frames(body, field, frames, cfg)
    sampler = FieldSampler(field)
    init_idx = init_joint_indices(body.joint_names, cfg.init_joints)
    hands = hand_regions(body, cp, cfg) if cfg.hand_handling else None
    base_seed = int(torch.randint(2**31 - 1, (1,), generator=generator))
    torch.manual_seed(base_seed)  # network init
    prior = None
    if cfg.body_prior > 0:
        tp = tr.timer()
        prior = BodyPrior.of_body(body.posed_vertices(cp).detach().cpu().numpy(), body.faces.cpu().numpy(),
                                  field.centre.float(), field.side, scale=cfg.body_prior,
                                  band=cfg.body_prior_band, resolution=cfg.body_prior_resolution)
        stats["body_prior_s"] = tr.timer() - tp
    model = OccupancyNetwork(body.num_joints, cfg, centre=field.centre.float(), side=field.side,
                             prior=prior).to(dev)
    stats["train_precision"] = resolve_precision(cfg.train_precision, dev)
    stats["device"] = str(dev)
    optimiser = make_optimiser(model, cfg)
    main = dist_ctx is None or dist_ctx.is_main
    cond_all = pose_condition(torch.stack([f.pose for f in tf])).float().to(dev)  # (F, 3(J-1))
    state = tr.TrainState(model, optimiser, torch.Generator().manual_seed(base_seed + 1),
                          base_seed=base_seed, losses=[])
    ckpt = latest_checkpoint(out_dir) if resume else None
    if ckpt is not None:
        tr.load_checkpoint(ckpt, state)
        log.info("resumed from %s (step %d)", ckpt, state.step)
    elif cfg.init == "body" and cfg.init_steps:
        from fite.template.body_init import body_samples, fit_body

        tb = tr.timer()
        lower = (field.centre - field.side / 2).numpy()
        samples = body_samples(body, cp, lower, field.side, cfg, seed=base_seed + 3)
        stats["init_bce"] = fit_body(model, samples, cond_all, cfg,
                                     generator=torch.Generator().manual_seed(base_seed + 4))
        stats["init_s"] = tr.timer() - tb
        log.info("network fitted to the canonical body in %.1f s (BCE %.4f)", stats["init_s"], stats["init_bce"])
    logits = _logit_fn(model, dist_ctx)  # after the body fit: DDP starts every rank from rank 0's weights
    if main:
        truncate_log(Path(out_dir) / "log.jsonl", state.step if ckpt is not None else -1)  # lines after it
    hs = None
    if hands is not None:
        hs = hand_samples(body, cp, hands, cfg,
                          generator=torch.Generator().manual_seed(state.base_seed + 2))
        hs_x, hs_label = hs.x_c.to(dev), hs.label.to(dev)
    stats["setup_s"] = tr.timer() - t0
    pools, pool_round = None, -1
    stats["pool_build_s"] = 0.0
    model.hidden_bf16 = stats["train_precision"] == "bfloat16"
    scalars = ScalarLog(tensorboard, first_step=state.step + 1) if main and tensorboard is not None else None
    bar = tqdm(total=cfg.steps, initial=state.step, disable=not (progress and main), desc="template")
    t_train = tr.timer()
    while state.step < cfg.steps:
        step = state.step
        if cfg.correspondences == "pool":
            rnd = step // cfg.pool_refresh if cfg.pool_refresh else 0
            if rnd != pool_round:
                tp = tr.timer()
                pools = build_pool(tf, sampler, init_idx, hands, cfg,
                                   seed=state.base_seed + 1000 * (rnd + 1), device=dev)
                stats["pool_build_s"] += tr.timer() - tp
                stats["pool_candidates_per_point"] = float(np.mean(
                    [float(p.valid.sum()) / len(p.label) for p in pools]))
                pool_round = rnd
        if cfg.fourier_anneal > 0:
            model.fourier_progress = min(1.0, step / (cfg.fourier_anneal * cfg.steps))
        items = tr.frame_order(len(tf), cfg.batch_size, step, state.base_seed)
        gen = state.generator
        if dist_ctx is not None:  # this rank's share, drawn from a stream of its own per step (resumable)
            items = local_slice(items, dist_ctx)
            gen = torch.Generator().manual_seed((state.base_seed * 1_000_003 + step) * 1009 + dist_ctx.rank)
        if cfg.correspondences == "pool":
            batch = batch_to(draw_batch(pools, items, cfg, gen), dev)
        else:
            batch = per_step_batch(tf, items, sampler, init_idx, hands, cfg, gen, device=dev)
        hx = hl = None
        if hs is not None and len(hs.x_c):
            pick = torch.randint(len(hs.x_c), (len(items) * cfg.hand_points,), generator=gen).to(dev)
            hx, hl = hs_x[pick], hs_label[pick]
        loss, parts = tr.step_loss(logits, batch, cond_all[torch.tensor(items, device=dev)], hx, hl, cfg,
                                   one_forward=dist_ctx is not None)
        if dist_ctx is not None:
            parts = dict(zip(parts, map(float, mean_across(torch.tensor(list(parts.values()), device=dev), dist_ctx)),
                             strict=True))
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        for group in optimiser.param_groups:
            group["lr"] = tr.learning_rate(cfg, step) * group.get("lr_scale", 1.0)
        optimiser.step()
        state.step += 1
        state.losses.append([state.step, parts["loss"], parts["occ"], parts.get("hand", 0.0)])
        bar.update(1)
        if main and (state.step % cfg.log_every == 0 or state.step == cfg.steps):
            bar.set_postfix(loss=f"{parts['loss']:.4f}")
            line = {"step": state.step, **parts, "lr": tr.learning_rate(cfg, step)}
            append_log_line(out_dir / "log.jsonl", line)
            if scalars is not None:
                scalars.add(line)
        if main and (state.step % cfg.checkpoint_every == 0 or state.step == cfg.steps):
            tr.save_checkpoint(out_dir, state, dataclasses.asdict(cfg))
            tr.save_loss_curve(out_dir / "loss.png", state.losses)  # a long run shows its progress
            if scalars is not None:
                scalars.flush()
    bar.close()
    if scalars is not None:
        scalars.close()
    model.hidden_bf16 = False  # extraction and every later caller: float32
    model.fourier_progress = 1.0
    stats["train_s"] = tr.timer() - t_train
    if not main:
        return None
    tr.save_loss_curve(out_dir / "loss.png", state.losses)
    t_ex = tr.timer()
    k = least_posed(torch.stack([f.pose for f in tf]), cp)
    fill = hands if cfg.fill_finger_gaps else None
    dense = extract_template_mesh(model, field, cond_all[k : k + 1], cfg, hands=fill)  # the points' mesh
    mesh = dense
    if cfg.mesh_resolution is not None and cfg.mesh_resolution != cfg.resolution:  # published: 256 and 512
        mesh = extract_template_mesh(model, field, cond_all[k : k + 1],
                                     dataclasses.replace(cfg, resolution=cfg.mesh_resolution), hands=fill)
    stats["extract_s"] = tr.timer() - t_ex
    t_fps = tr.timer()
    idx = ex.farthest_point_sampling(dense.v, cfg.num_points, start=0)
    stats["fps_s"] = tr.timer() - t_fps
    normals = vertex_normals(dense.v, dense.f, method="trimesh")
    w_dense = ex.field_weights(sampler.query, dense.v)
    w = w_dense if mesh is dense else ex.field_weights(sampler.query, mesh.v)
    stats.update(total_s=tr.timer() - t0, num_evaluated=mesh.num_evaluated + (0 if mesh is dense else
                                                                               dense.num_evaluated),
                 num_vertices=len(mesh.v), points_mesh_vertices=len(dense.v), steps=state.step)
    return TemplateResult(
        verts_mesh=mesh.v, faces_mesh=mesh.f, weights_mesh=w,
        verts_downsampled=dense.v[idx].astype(np.float32), normals_downsampled=normals[idx],
        weights_downsampled=w_dense[idx], extraction_frame=tf[k].name, model=model, stats=stats,
    )


class _Logits(torch.nn.Module):
    """``model.flat`` as a module's forward, so DDP sees one forward per step."""

    def __init__(self, model: OccupancyNetwork) -> None:
        super().__init__()
        self.model = model

    def forward(self, x_c: Tensor, cond: Tensor, frame: Tensor) -> Tensor:
        return self.model.flat(x_c, cond, frame)


def _logit_fn(model: OccupancyNetwork, dist_ctx):
    """``flat(x_c, cond, frame)`` logits: the model's own, or under DDP one wrapped forward per step
    (the near-hand points join the scan points' forward: DDP allows one forward before backward)."""
    if dist_ctx is None:
        return model.flat
    from torch.nn.parallel import DistributedDataParallel

    ddp = DistributedDataParallel(_Logits(model), forward_sync_buffers=False)
    return ddp


def extract_template_mesh(model: OccupancyNetwork, field: SkinningField, cond: Tensor,
                          cfg: TemplateConfig, *, hands: HandRegions | None = None) -> ex.ExtractedMesh:
    """Canonical occupancy (no deformer) with one pose condition, over the field's cube (§3.8);
    with ``hands`` (HandRegions), the finger boxes are filled slice by slice first."""

    def logit_fn(p: np.ndarray) -> np.ndarray:
        out = []
        with torch.no_grad():
            for s in range(0, len(p), cfg.eval_chunk):
                x = torch.from_numpy(p[s : s + cfg.eval_chunk])[None].to(cond.device)
                out.append(model(x, cond)[0].float().cpu())
        return torch.cat(out).numpy()

    lower = (field.centre - field.side / 2).numpy()
    return ex.extract_levelset(logit_fn, lower, field.side, resolution=cfg.resolution,
                               coarse_resolution=cfg.coarse_resolution,
                               fill_boxes=None if hands is None else
                               hands.boxes(from_wrist=True, margin=cfg.hand_margin))


RUN_KIND = "template run"


def run_template(subject, cfg: TemplateConfig, *, preset: str = "", seed: int = 0, resume: bool = False,
                 fresh: bool = False, progress: bool = True, dist_ctx=None,
                 tensorboard: bool = False, device: torch.device | str = "cpu") -> TemplateResult | None:
    """Stage 1 on a subject folder: train and extract its template from ``fite/skinning.npz`` and the
    training scans, then write ``fite/template.npz`` (published keys + provenance), ``template.ply`` and
    ``template.png``; checkpoints, the log and ``loss.png`` go to ``fite/template_run/`` (with
    ``tensorboard``, the log's scalars also to ``fite/template_run/tensorboard/``); ``device`` trains it
    (:func:`build_template`)."""
    from fite._util.owned import owned_folder
    from fite.data import NEEDS
    from fite.errors import DataError
    from fite.skinning import load_skinning_field, read_field_header
    from fite.template import io

    body = subject.body
    field_path = subject.skinning_path
    if not field_path.is_file():
        raise DataError(f"{field_path}: file not found; run `fite skinning {subject.root}` first")
    field = load_skinning_field(field_path, body=body)
    frames = list(subject.iter_frames("train", needs=NEEDS["template"]))
    if not frames:
        raise DataError(f"{subject.root / 'train'}: no training frames")
    run_dir = subject.template_run_dir
    main = dist_ctx is None or dist_ctx.is_main
    holding = owned_folder(run_dir, RUN_KIND, legacy_marker="log.jsonl", fresh=fresh) if main \
        else contextlib.nullcontext()
    with holding:
        if dist_ctx is not None:
            import torch.distributed as dist

            dist.barrier()  # rank 0 has cleared (--fresh) and locked the folder
        res = build_template(body, field, frames, cfg, out_dir=run_dir,
                             generator=torch.Generator().manual_seed(seed), progress=progress, resume=resume,
                             dist_ctx=dist_ctx, tensorboard=run_dir / "tensorboard" if tensorboard else None,
                             device=device)
    if res is None:
        return None
    out = subject.template_path
    io.save_template(out, res, body_hash=body.hash, field_header=read_field_header(field_path),
                     settings={"preset": preset, **dataclasses.asdict(cfg)})
    io.save_ply(subject.artefact_dir / "template.ply", res.verts_mesh, res.faces_mesh)
    posed = []
    for fr in prepare_frames(body, field, frames[:: max(1, len(frames) // 3)][:3], cfg):
        posed.append((fr.name, io.posed_template(res.verts_mesh, res.weights_mesh, fr.B), fr.v, fr.f))
    io.save_picture(subject.artefact_dir / "template.png", res, posed)
    return res
