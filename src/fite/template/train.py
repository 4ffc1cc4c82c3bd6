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

from fite._util.io import atomic_write
from fite.errors import DataError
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


def step_loss(model: OccupancyNetwork, batch: Batch, cond: Tensor, hand_x: Tensor | None,
              hand_label: Tensor | None, cfg: TemplateConfig) -> tuple[Tensor, dict]:
    """Occupancy BCE on the aggregated logits + near-hand BCE (method §3.7)."""
    logit = model.flat(batch.x_c, cond, batch.frame)
    agg = aggregate_logits(logit, batch.owner, batch.valid, batch.num_points, cfg.soft_blend)
    occ = F.binary_cross_entropy_with_logits(agg, batch.label)
    parts = {"occ": float(occ.detach())}
    loss = occ
    if hand_x is not None and len(hand_x):
        B = cond.shape[0]
        n = hand_x.shape[0] // B
        frame = torch.arange(B).repeat_interleave(n)
        hl = model.flat(hand_x, cond, frame)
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


def checkpoint_path(out_dir: Path, step: int) -> Path:
    return Path(out_dir) / "checkpoints" / f"step-{step:09d}.pt"


def save_checkpoint(out_dir: Path, state: TrainState, cfg_dict: dict) -> Path:
    """Write ``step-NNNNNNNNN.pt`` atomically (model, optimiser, step, RNG states, losses)."""
    path = checkpoint_path(out_dir, state.step)
    blob = {
        "model": state.model.state_dict(),
        "optimiser": state.optimiser.state_dict(),
        "step": state.step,
        "base_seed": state.base_seed,
        "generator": state.generator.get_state(),
        "torch_rng": torch.get_rng_state(),
        "losses": torch.tensor(state.losses or [], dtype=torch.float64),
        "config": json.dumps(cfg_dict, sort_keys=True),
    }
    with atomic_write(path) as f:
        torch.save(blob, f)
    return path


def latest_checkpoint(out_dir: Path) -> Path | None:
    paths = sorted((Path(out_dir) / "checkpoints").glob("step-*.pt"))
    return paths[-1] if paths else None


def load_checkpoint(path: Path, state: TrainState) -> None:
    """Restore ``state`` in place from a checkpoint (``torch.load(weights_only=True)``)."""
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated or foreign file; weights_only refuses code
        raise DataError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from e
    try:
        state.model.load_state_dict(blob["model"])
        state.optimiser.load_state_dict(blob["optimiser"])
        state.step = int(blob["step"])
        state.base_seed = int(blob["base_seed"])
        state.generator.set_state(blob["generator"])
        torch.set_rng_state(blob["torch_rng"])
        state.losses = blob["losses"].tolist()
    except (KeyError, RuntimeError, TypeError, ValueError, AttributeError) as e:
        first = " ".join(str(e).split())[:300]
        raise DataError(f"{path}: the checkpoint does not fit this template configuration "
                        f"({type(e).__name__}: {first}); use the settings it was trained with, or --fresh") from e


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
    from fite._util.deps import require

    require("matplotlib", feature="loss curves")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not losses:
        return
    t = torch.tensor(losses)
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    for c, name in ((1, "total"), (2, "occupancy"), (3, "near-hand")):
        ax.plot(t[:, 0].numpy(), t[:, c].numpy(), label=name, lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("BCE")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_write(path) as f:
        fig.savefig(f, format="png")
    plt.close(fig)


def log_line(out_dir: Path, record: dict) -> None:
    with open(Path(out_dir) / "log.jsonl", "a") as f:
        f.write(json.dumps(record) + "\n")


def timer() -> float:
    return time.perf_counter()
