"""Training of the canonical occupancy network (method §3.3, §3.7): aggregation, loss, loop.

Each step takes ``batch_size`` frames (epoch-shuffled), their points' canonical candidates (from the
pool, or solved on the spot with ``correspondences="per-step"``), evaluates the MLP on the candidates
with each frame's pose condition, aggregates per point with the softmax of soft_blend × probability
over valid candidates, and adds the near-hand BCE. Adam, gradient-norm clipping. Checkpoints (model,
optimiser, step, RNG states, losses) are written atomically and a run resumes from the latest one.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor
from torch.nn import functional as F

from fite._util import checkpoints as ckpt
from fite._util.checkpoints import restore_train_state, rows_tensor, train_state
from fite._util.plots import loss_figure
from fite.template.config import TemplateConfig
from fite.template.network import OccupancyNetwork
from fite.template.pool import Batch

log = logging.getLogger(__name__)

PROB_EPS = torch.finfo(torch.float32).eps  # torch's probs→logits clamp: |logit| ≤ ≈15.9


def aggregate_logits(logit: Tensor, owner: Tensor, valid: Tensor, num_points: int,
                     soft_blend: float) -> Tensor:
    """Softmax aggregation over candidates (method §3.7, training mode).

    Args:
        logit: (C,) candidate logits; owner: (C,) int64 point of each; valid: (C,) bool.
        num_points: M, the number of points.
        soft_blend: the sharpness (5).

    Returns:
        (M,) aggregated logits; a point without a valid candidate gets p = 0 (logit ≈ −15.9).
    """
    p = torch.sigmoid(logit)
    alpha = torch.exp(soft_blend * p) * valid.to(p.dtype)
    num = torch.zeros(num_points, dtype=p.dtype, device=p.device).index_add(0, owner, alpha * p)
    den = torch.zeros(num_points, dtype=p.dtype, device=p.device).index_add(0, owner, alpha)
    prob = torch.where(den > 0, num / den.clamp_min(1e-30), torch.zeros_like(num))
    prob = prob.clamp(PROB_EPS, 1 - PROB_EPS)
    return torch.log(prob) - torch.log1p(-prob)


def max_logits(logit: Tensor, owner: Tensor, valid: Tensor, num_points: int) -> Tensor:
    """Evaluation-mode aggregation: the largest valid logit per point (−inf if none)."""
    out = torch.full((num_points,), -math.inf, dtype=logit.dtype, device=logit.device)
    masked = torch.where(valid, logit, torch.full_like(logit, -math.inf))
    return out.scatter_reduce(0, owner, masked, reduce="amax")


def step_loss(flat, batch: Batch, cond: Tensor, hand_x: Tensor | None,
              hand_label: Tensor | None, cfg: TemplateConfig, *, one_forward: bool = False) -> tuple[Tensor, dict]:
    """Occupancy BCE on the aggregated logits + near-hand BCE (method §3.7).

    ``flat(x_c, cond, frame)`` gives the logits (``OccupancyNetwork.flat``, or a DDP module of it);
    ``one_forward`` sends the scan and near-hand points through one call, as DDP needs (one forward per
    backward).
    """
    hand = hand_x is not None and len(hand_x)
    if hand:
        B = cond.shape[0]
        hand_frame = torch.arange(B, device=cond.device).repeat_interleave(hand_x.shape[0] // B)
    if hand and one_forward:
        both = flat(torch.cat([batch.x_c, hand_x]), cond, torch.cat([batch.frame, hand_frame]))
        logit, hl = both[:len(batch.x_c)], both[len(batch.x_c):]
    else:
        logit = flat(batch.x_c, cond, batch.frame)
        hl = flat(hand_x, cond, hand_frame) if hand else None
    agg = aggregate_logits(logit, batch.owner, batch.valid, batch.num_points, cfg.soft_blend)
    occ = F.binary_cross_entropy_with_logits(agg, batch.label)
    parts = {"occ": float(occ.detach())}
    loss = occ
    if hand:
        hand = F.binary_cross_entropy_with_logits(hl, hand_label)
        parts["hand"] = float(hand.detach())
        loss = loss + hand
    parts["loss"] = float(loss.detach())
    return loss, parts


@dataclass
class TrainState:
    """Mutable training state that a checkpoint restores."""

    model: OccupancyNetwork
    optimiser: torch.optim.Optimizer
    generator: torch.Generator
    step: int = 0
    base_seed: int = 0
    losses: list | None = None


def learning_rate(cfg, step: int) -> float:
    """Learning rate of step ``step`` (0-based) under ``cfg.lr_decay``."""
    if cfg.lr_decay == "none" or cfg.steps <= 1:
        return cfg.lr
    t = min(step / (cfg.steps - 1), 1.0)
    return cfg.lr * (cfg.lr_final + (1 - cfg.lr_final) * 0.5 * (1 + math.cos(math.pi * t)))


def save_checkpoint(out_dir: Path, state: TrainState, cfg_dict: dict) -> Path:
    """Write ``step-NNNNNNNNN.pt`` atomically (model, optimiser, step, RNG states, losses)."""
    blob = {
        **train_state(state.model, state.optimiser),
        "step": state.step,
        "base_seed": state.base_seed,
        "generator": state.generator.get_state(),
        "losses": rows_tensor(state.losses or []),
        "config": json.dumps(cfg_dict, sort_keys=True),
    }
    return ckpt.save_checkpoint(out_dir, blob)


def load_checkpoint(path: Path, state: TrainState) -> None:
    """Restore ``state`` in place from a checkpoint (``torch.load(weights_only=True)``)."""
    blob = ckpt.read_checkpoint(path)
    try:
        restore_train_state(blob, state.model, state.optimiser)
        state.step = int(blob["step"])
        state.base_seed = int(blob["base_seed"])
        state.generator.set_state(blob["generator"])
        state.losses = blob["losses"].tolist()
    except (KeyError, RuntimeError, TypeError, ValueError, AttributeError) as e:
        raise ckpt.checkpoint_mismatch(path, e, fits="this template configuration", otherwise="--fresh") from e


def frame_order(num_frames: int, batch_size: int, step: int, seed: int) -> list[int]:
    """Frames of step ``step``: consecutive slices of per-epoch permutations (deterministic)."""
    per_epoch = max(1, num_frames // batch_size) if num_frames >= batch_size else 1
    epoch, k = divmod(step, per_epoch)
    g = torch.Generator().manual_seed(seed * 1_000_003 + epoch)
    if num_frames >= batch_size:
        perm = torch.randperm(num_frames, generator=g)
        return perm[k * batch_size : (k + 1) * batch_size].tolist()
    return torch.randint(num_frames, (batch_size,), generator=g).tolist()


def save_loss_curve(path: Path, losses: list) -> None:
    """PNG of the loss per step (columns: step, loss, occ, hand)."""
    if not losses:
        return
    t = torch.tensor(losses)
    with loss_figure(path, figsize=(6, 3.5)) as (ax,):
        for c, name in ((1, "total"), (2, "occupancy"), (3, "near-hand")):
            ax.plot(t[:, 0].numpy(), t[:, c].numpy(), label=name, lw=0.8)
        ax.set_ylabel("BCE")
        ax.legend()
        ax.grid(alpha=0.3)


def timer() -> float:
    """Seconds of ``time.perf_counter``."""
    return time.perf_counter()
