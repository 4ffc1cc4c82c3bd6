"""Training the shared point avatar on several subjects (method §4.2, §4.6), resumable bit for bit.

Frames are preloaded (pose, translation, a fixed subset of scan points minus the translation); each
step's posmaps are gathered on the fly from the posed template (no renderer). Batches mix subjects;
the networks are shared and each subject has its own feature slice. The data order of epoch e is a
permutation drawn from a generator seeded with (seed, e), stored in every checkpoint; with fixed
threads and in-process loading a resumed run reproduces the uninterrupted one exactly.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from fite._util.checkpoints import restore_train_state, rows_tensor, train_state
from fite._util.distributed import DistContext, local_slice, mean_across
from fite._util.io import append_log_line, truncate_log
from fite._util.plots import loss_figure
from fite._util.tensorboard import ScalarLog
from fite._util.tensors import dataclass_to
from fite.avatar import io
from fite.avatar.config import AvatarConfig
from fite.avatar.losses import avatar_losses
from fite.avatar.methods import feature_shape, make_model
from fite.avatar.model import GeomFeatures, SubjectData, prepare_inputs
from fite.data import NEEDS, ScanFrame, Subject, read_frame
from fite.errors import DataError

log = logging.getLogger(__name__)

__all__ = ["TrainFrame", "TrainState", "load_frames", "to_train_frame", "new_state", "train_avatar", "epoch_order"]


@dataclass(frozen=True)
class TrainFrame:
    """One preloaded training frame.

    Attributes:
        subject_id: index into the run's subjects.
        pose: (J, 3) float32 full pose. transl: (3,) float32.
        points: (M, 3) float32 scan points minus transl. normals: (M, 3) float32 unit normals.
        name: frame name.
    """

    subject_id: int
    pose: Tensor
    transl: Tensor
    points: Tensor
    normals: Tensor
    name: str

    def to(self, device: torch.device | str) -> TrainFrame:
        """The frame's tensors on ``device``."""
        return dataclass_to(self, device)


def to_train_frame(fr: ScanFrame, subject_id: int, cfg: AvatarConfig,
                   rng: np.random.Generator) -> TrainFrame:
    """A read frame → TrainFrame: ``cfg.scan_points`` scan points kept, translation removed."""
    pc, n = fr.scan_pc, fr.scan_n
    if cfg.scan_points and len(pc) > cfg.scan_points:
        keep = np.sort(rng.choice(len(pc), cfg.scan_points, replace=False))
        pc, n = pc[keep], n[keep]
    t = torch.as_tensor(fr.transl, dtype=torch.float32)
    n = torch.nn.functional.normalize(torch.as_tensor(n, dtype=torch.float32), dim=-1)
    return TrainFrame(subject_id, torch.as_tensor(fr.pose, dtype=torch.float32), t,
                      torch.as_tensor(pc, dtype=torch.float32) - t, n, fr.name)


def load_frames(subject: Subject, subject_id: int, cfg: AvatarConfig, *, split: str = "train",
                seed: int = 0) -> list[TrainFrame]:
    """Read a split's frames; keep ``cfg.scan_points`` scan points per frame (fixed, seeded).

    Frames may hold different point counts (the losses take each frame's points separately), but
    every pose must have the body's joint count, checked here rather than deep in the batching.
    """
    paths = subject.frame_paths(split)
    if not paths:
        raise DataError(f"{subject.root / split}: no frames; stage 2 needs {split} scans")
    rng = np.random.default_rng(seed)
    J = subject.num_joints
    return [to_train_frame(read_frame(p, needs=NEEDS["avatar"], num_joints=J), subject_id, cfg, rng)
            for p in paths]


@dataclass
class TrainState:
    """Mutable training state; a checkpoint restores all of it."""

    model: torch.nn.Module
    features: GeomFeatures
    optimiser: torch.optim.Optimizer
    step: int = 0
    seed: int = 0
    history: list = field(default_factory=list)
    train_seconds: float = 0.0  # wall time of the optimisation steps, summed over resumed sessions


def new_state(cfg: AvatarConfig, num_subjects: int, *, seed: int = 0, cross_rank_bn: bool = False,
              device: torch.device | str = "cpu") -> TrainState:
    """Fresh networks, N(0, σ²) features and Adam with the two published learning rates
    (``cross_rank_bn``: batch norm over the ranks' global batch, before the optimiser sees the layers),
    all on ``device`` (initialised on the CPU first, so every device starts from the same values)."""
    torch.manual_seed(seed)
    model = make_model(cfg)
    if cross_rank_bn:
        from fite._util.distributed import convert_batchnorm

        convert_batchnorm(model)
    gen = torch.Generator().manual_seed(seed + 1)
    feats = GeomFeatures(num_subjects, cfg.c_geom, feature_shape(cfg), std=cfg.feature_init_std,
                         generator=gen)
    model, feats = model.to(device), feats.to(device)
    opt = torch.optim.Adam([{"params": model.parameters(), "lr": cfg.lr},
                            {"params": feats.parameters(), "lr": cfg.lr_geomfeat}])
    return TrainState(model, feats, opt, 0, seed)


def epoch_order(num_frames: int, epoch: int, seed: int) -> Tensor:
    """(num_frames,) int64 shuffled frame order of one epoch (deterministic in seed and epoch)."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    return torch.randperm(num_frames, generator=g)


def state_blob(state: TrainState, order: Tensor, subjects: Sequence[str], cfg_json: str) -> dict:
    """The checkpoint of ``state``: networks, features, optimiser, step, seed, RNG, data order, history."""
    return {
        **train_state(state.model, state.optimiser), "features": state.features.g.detach().cpu().clone(),
        "step": state.step, "seed": state.seed, "data_order": order.clone(),
        "subjects": list(subjects), "config": cfg_json, "history": rows_tensor(state.history, 8),
        "train_seconds": float(state.train_seconds),
    }


def restore_state(state: TrainState, blob: dict) -> Tensor:
    """Load a checkpoint blob into ``state`` in place; returns the stored data order."""
    restore_train_state(blob, state.model, state.optimiser)
    with torch.no_grad():
        state.features.g.copy_(blob["features"])
    state.step, state.seed = int(blob["step"]), int(blob["seed"])
    state.history = blob["history"].tolist()
    state.train_seconds = float(blob.get("train_seconds", 0.0))  # checkpoints before it was kept: 0
    return blob["data_order"]


def train_avatar(
    subjects: Sequence[SubjectData],
    frames: Sequence[TrainFrame],
    cfg: AvatarConfig,
    *,
    run_dir: str | Path,
    seed: int = 0,
    resume: bool = False,
    progress: bool = False,
    stop_after: int | None = None,
    preview: Callable[[int, object, list], None] | None = None,
    dist_ctx: DistContext | None = None,
    tensorboard: str | Path | None = None,
    on_checkpoint: Callable[[TrainState], None] | None = None,
    device: torch.device | str = "cpu",
) -> TrainState:
    """Stage 2 entry: train (or resume) the shared avatar; writes checkpoints and ``log.jsonl``.

    Args:
        subjects: the run's subjects (same number of points).
        frames: every training frame of every subject.
        cfg: the avatar config.
        run_dir: ``runs/<name>``.
        seed: seeds initialisation and the data order.
        resume: continue from the latest checkpoint in ``run_dir``.
        progress: show a tqdm bar with ETA and the loss.
        stop_after: stop (without saving) after this global step — simulates a kill in tests.
        preview: called as ``preview(step, output, batch_frames)`` every ``cfg.preview_every`` steps.
        dist_ctx: the process group when several ranks train (:mod:`fite._util.distributed`): each takes
            its share of every global batch, DDP averages the gradients, rank 0 alone writes.
        tensorboard: also write every ``log.jsonl`` line as TensorBoard scalars into this folder
            (needs the ``tensorboard`` package; :class:`fite._util.tensorboard.ScalarLog`).
        on_checkpoint: called as ``on_checkpoint(state)`` after each checkpoint is written (the run's
            loss curves are redrawn there, so a long run shows its progress).
        device: where the networks, features, subjects' posmap gathers, frames and losses live (the
            frames and subjects are copied there once; the data order stays on the CPU generator).

    Returns:
        the final TrainState.
    """
    from tqdm import tqdm

    run_dir = Path(run_dir)
    B = min(cfg.batch_size, len(frames))
    per_epoch = max(1, len(frames) // B)  # drop_last
    total = cfg.epochs * per_epoch
    main = dist_ctx is None or dist_ctx.is_main
    local_slice(list(range(B)), dist_ctx)  # a batch that does not divide over the ranks fails here, not at step 1
    dev = torch.device(device)
    subjects = [s.to(dev) for s in subjects]
    frames = [f.to(dev) for f in frames]
    state = new_state(cfg, len(subjects), seed=seed, cross_rank_bn=dist_ctx is not None, device=dev)
    cfg_json = json.dumps(cfg.__dict__, sort_keys=True)
    names = [s.name for s in subjects]
    order = epoch_order(len(frames), 0, seed)
    log_path = run_dir / "log.jsonl"
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
    if resume and (ckpt := io.latest_checkpoint(run_dir)) is not None:
        blob = io.load_checkpoint(ckpt)
        if blob["subjects"] != names:
            raise DataError(f"{ckpt}: trained on subjects {blob['subjects']}, not {names}")
        try:
            order = restore_state(state, blob)
        except (KeyError, RuntimeError, TypeError, ValueError) as e:
            raise io.checkpoint_mismatch(ckpt, e) from e
        if main:
            truncate_log(log_path, state.step)
        log.info("resumed from %s (step %d of %d)", ckpt, state.step, total)
    elif main and log_path.exists():
        log_path.unlink()
    state.model.train()
    forward = training_forward(state, cfg, dist_ctx, dev)
    scalars = ScalarLog(tensorboard, first_step=state.step + 1) if main and tensorboard is not None else None
    bar = tqdm(total=total, initial=state.step, disable=not (progress and main), desc="fite train",
               unit="step", dynamic_ncols=True)
    t0 = last = time.perf_counter()
    while state.step < total:
        epoch, k = divmod(state.step, per_epoch)
        if k == 0:
            order = epoch_order(len(frames), epoch, seed)
        batch = local_slice([frames[int(i)] for i in order[k * B:(k + 1) * B]], dist_ctx)
        ids = torch.tensor([f.subject_id for f in batch], device=dev)
        posmaps, grid, p, M = prepare_inputs(subjects, ids.tolist(), torch.stack([f.pose for f in batch]))
        out, g = forward(posmaps, grid, ids, p, M)
        terms = avatar_losses(out, g, [(f.points, f.normals) for f in batch], cfg, epoch)
        state.optimiser.zero_grad(set_to_none=True)
        terms.total.backward()
        state.optimiser.step()
        state.step += 1
        now = time.perf_counter()
        state.train_seconds += now - last
        last = now
        vals = _term_values(terms, dist_ctx)
        state.history.append([state.step, epoch] + [vals[k] for k in
                             ("total", "s2m", "m2s", "normal", "rgl", "latent")])
        bar.update(1)
        bar.set_postfix(loss=f"{vals['total']:.4g}", s2m=f"{vals['s2m']:.2e}")
        if main and (state.step % cfg.log_every == 0 or state.step == total):
            line = {"step": state.step, "epoch": epoch, **vals, **_learning_rates(state.optimiser),
                    "elapsed_s": round(time.perf_counter() - t0, 3)}
            append_log_line(log_path, line)
            if scalars is not None:
                scalars.add(line)
        if main and preview is not None and cfg.preview_every and state.step % cfg.preview_every == 0:
            preview(state.step, out, batch)
        if stop_after is not None and state.step >= stop_after:
            break
        if main and (state.step % cfg.checkpoint_every == 0 or state.step == total):
            io.save_checkpoint(run_dir, state_blob(state, order, names, cfg_json))
            if scalars is not None:
                scalars.flush()
            if on_checkpoint is not None:
                on_checkpoint(state)
    bar.close()
    if scalars is not None:
        scalars.close()  # events after the last checkpoint's flush are lost on a crash, as a resume drops them
    return state


def _learning_rates(optimiser: torch.optim.Optimizer) -> dict[str, float]:
    """The networks' and the features' Adam learning rates, as ``log.jsonl`` records them."""
    groups = optimiser.param_groups
    return {"lr": float(groups[0]["lr"]), "lr_geomfeat": float(groups[1]["lr"])}


def training_forward(state: TrainState, cfg: AvatarConfig, dist_ctx: DistContext | None, device: torch.device):
    """``forward(posmaps, grid, ids, p, M) → (output, g)``: the networks directly (through
    ``torch.compile`` with ``cfg.compile``), or under DDP; in bfloat16 autocast with
    ``cfg.train_precision``, the outputs back in float32 for the losses."""
    from fite.template.network import resolve_precision

    low = resolve_precision(cfg.train_precision, device) == "bfloat16"
    if dist_ctx is None:
        model = torch.compile(state.model) if cfg.compile else state.model

        def inner(posmaps, grid, ids, p, M):
            g = state.features(ids)
            return model(posmaps, grid, g, p, M), g
    else:
        from fite._util.distributed import wrap_networks

        inner = wrap_networks(state.model, state.features, dist_ctx, unused=cfg.unet_wiring == "published"
                              or (cfg.method == "fite" and not cfg.predeform))
        if cfg.compile:
            inner = torch.compile(inner)
    if not low:
        return inner

    def forward(posmaps, grid, ids, p, M):
        with torch.autocast(device.type, dtype=torch.bfloat16):
            out, g = inner(posmaps, grid, ids, p, M)
        return as_float32(out), g

    return forward


def as_float32(out):
    """An AvatarOutput with every tensor in float32 (after a bfloat16 autocast forward)."""
    return dataclasses.replace(out, **{f.name: getattr(out, f.name).float() for f in dataclasses.fields(out)
                                       if isinstance(getattr(out, f.name), Tensor)})


def _term_values(terms, dist_ctx: DistContext | None) -> dict[str, float]:
    """The loss terms as floats; with several ranks, their mean over the ranks (the global batch's)."""
    if dist_ctx is None:
        return terms.as_floats()
    keys = ("total", "s2m", "m2s", "normal", "rgl", "latent", "predef")
    vals = mean_across(torch.stack([getattr(terms, k).detach() for k in keys]), dist_ctx)
    return dict(zip(keys, map(float, vals), strict=True))


def save_loss_curves(path: str | Path, history: list) -> None:
    """PNG of the loss terms per step (log scale)."""
    if not history:
        return
    h = np.asarray(history, dtype=np.float64)
    with loss_figure(path, 2, figsize=(10, 3.5)) as axes:
        for c, name in ((2, "total"),):
            axes[0].plot(h[:, 0], h[:, c], lw=0.6, label=name)
        for c, name in ((3, "s2m"), (4, "m2s (plane)"), (5, "normal L1"), (6, "rgl"), (7, "latent")):
            axes[1].plot(h[:, 0], np.maximum(h[:, c], 1e-12), lw=0.6, label=name)
        for ax in axes:
            ax.legend(fontsize=7)
        axes[0].set_title("total loss")
        axes[1].set_title("terms (unweighted)")
