"""Training samples of stage 1 (method §3.3) and the per-frame correspondence pool.

A training frame's sample points are near-surface points (scan vertices + N(0, σ²)) and uniform points
in a box scaled to the body, labelled inside/outside the closed scan by winding number. Their
canonical candidates come from the fixed-field Broyden search (§3.5), minus candidates in the finger
boxes (§3.6). The skinning is fixed, so a frame's candidates never change: ``build_pool`` solves them
once for ``pool_points`` points per frame, keeps the valid de-duplicated ones (``prune``), and a
training step then only draws subsets (``draw_batch``): MLP work only. ``per_step_batch`` draws fresh
points and solves them on the spot, as the published code does every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from fite.geometry.occupancy import OccupancyQuery
from fite.template.config import TemplateConfig
from fite.template.correspondence import (
    FieldSampler,
    compact,
    deduplicate,
    find_correspondences,
)
from fite.template.hands import HandRegions


@dataclass(frozen=True)
class TrainFrame:
    """One training scan, translation removed.

    Attributes:
        v: (V, 3) float64 closed scan vertices (posed frame, metres); f: (F, 3) int64 faces.
        pose: (J, 3) float64 pose; B: (J, 4, 4) float32 canonical→posed bone transforms.
        occupancy: the scan's winding-number query (built once).
        name: the frame's name.
    """

    v: np.ndarray
    f: np.ndarray
    pose: Tensor
    B: Tensor
    occupancy: OccupancyQuery
    name: str = ""


@dataclass(frozen=True)
class FramePool:
    """Pooled samples of one frame; the first ``num_local`` points are near-surface.

    Attributes:
        x_d: (N, 3) float32 posed points; label: (N,) float32 1 inside the scan.
        x_c: (N, K, 3) float32 candidates; valid: (N, K) bool (K = I, or the largest count if pruned).
    """

    x_d: Tensor
    label: Tensor
    x_c: Tensor
    valid: Tensor
    num_local: int


@dataclass(frozen=True)
class Batch:
    """Candidates of a training step, flattened.

    Attributes:
        x_c: (C, 3) float32 candidates; frame: (C,) int64 batch item of each; owner: (C,) int64 point.
        valid: (C,) bool; label: (M,) float32 labels of the M points; owner_frame: (M,) batch item.
    """

    x_c: Tensor
    frame: Tensor
    owner: Tensor
    valid: Tensor
    label: Tensor
    num_points: int


def sample_points(fr: TrainFrame, n_local: int, n_global: int, cfg: TemplateConfig,
                  generator: torch.Generator) -> Tensor:
    """(n_local + n_global, 3) float32 posed sample points of a frame (method §3.3)."""
    v = torch.from_numpy(fr.v)
    idx = torch.randint(len(v), (n_local,), generator=generator)  # by vertex, as published
    local = v[idx] + cfg.local_sigma * torch.randn(n_local, 3, generator=generator, dtype=v.dtype)
    u = torch.rand(n_global, 3, generator=generator, dtype=v.dtype) * 2 - 1
    if cfg.global_box == "fixed":
        return torch.cat([local, cfg.global_half_extent * u]).float()
    lo, hi = v.min(0).values, v.max(0).values
    half = cfg.global_scale * float((hi - lo).max()) / 2
    return torch.cat([local, (lo + hi) / 2 + half * u]).float()


def _candidates(points: Tensor, B: Tensor, sampler: FieldSampler, init_idx: list[int],
                hands: HandRegions | None, cfg: TemplateConfig) -> tuple[Tensor, Tensor]:
    """Candidates (F, N, I, 3) and validity (F, N, I) of (F, N, 3) posed points under (F, J, 4, 4)
    bone transforms: one batched Broyden call, minus the candidates in the finger boxes (§3.6)."""
    c = find_correspondences(sampler, points, B, init_idx, max_iterations=cfg.max_iterations,
                             convergence=cfg.convergence, divergence=cfg.divergence,
                             chunk_size=cfg.chunk_size, backend=cfg.broyden_backend)
    valid = c.valid
    if hands is not None and cfg.hand_handling:
        valid = valid & ~hands.contains(c.x_c)
    return c.x_c, valid


def solve_frame(points: Tensor, fr: TrainFrame, sampler: FieldSampler, init_idx: list[int],
                hands: HandRegions | None, cfg: TemplateConfig, *,
                device: torch.device | str = "cpu") -> tuple[Tensor, Tensor, Tensor]:
    """Labels (N,), candidates (N, I, 3) and validity (N, I) of one frame's points (CPU tensors); the
    Broyden search runs on ``device`` (the winding-number labels on the CPU)."""
    label = torch.from_numpy(fr.occupancy.inside(points.double().numpy())).float()
    x_c, valid = _candidates(points[None].to(device), fr.B[None].to(device), sampler, init_idx, hands, cfg)
    return label, x_c[0].cpu(), valid[0].cpu()


def build_pool(frames: list[TrainFrame], sampler: FieldSampler, init_idx: list[int],
               hands: HandRegions | None, cfg: TemplateConfig, *, seed: int,
               device: torch.device | str = "cpu") -> list[FramePool]:
    """One FramePool per frame (CPU tensors, solved on ``device``); frame k's points come from a
    generator seeded ``seed + k``."""
    pools = []
    n_local = int(round(cfg.pool_points * cfg.points_per_frame
                        / (cfg.points_per_frame + cfg.global_points_per_frame)))
    for k, fr in enumerate(frames):
        g = torch.Generator().manual_seed(seed + k)
        pts = sample_points(fr, n_local, cfg.pool_points - n_local, cfg, g)
        label, x_c, valid = solve_frame(pts, fr, sampler, init_idx, hands, cfg, device=device)
        if cfg.prune:
            valid = deduplicate(x_c, valid, cfg.dedup_distance)
            x_c, valid = compact(x_c, valid)
        pools.append(FramePool(pts, label, x_c, valid, n_local))
    return pools


def _flatten(x_c: list[Tensor], valid: list[Tensor], labels: list[Tensor], prune: bool) -> Batch:
    xs, fs, os_, vs, offset = [], [], [], [], 0
    for b, (xc, va) in enumerate(zip(x_c, valid, strict=True)):
        n, K = va.shape
        dev = va.device
        owner = (torch.arange(n, device=dev)[:, None] + offset).expand(n, K)
        if prune:
            xs.append(xc[va])
            os_.append(owner[va])
            vs.append(torch.ones(len(xs[-1]), dtype=torch.bool, device=dev))
        else:
            xs.append(xc.reshape(-1, 3))
            os_.append(owner.reshape(-1))
            vs.append(va.reshape(-1))
        fs.append(torch.full((len(xs[-1]),), b, dtype=torch.long, device=dev))
        offset += n
    return Batch(torch.cat(xs), torch.cat(fs), torch.cat(os_), torch.cat(vs), torch.cat(labels),
                 offset)


def batch_to(batch: Batch, device: torch.device | str) -> Batch:
    """The batch's tensors on ``device`` (from pinned memory, without blocking, when that is CUDA)."""
    device = torch.device(device)
    if batch.x_c.device == device:
        return batch
    cuda = device.type == "cuda"

    def move(t: Tensor) -> Tensor:
        return (t.pin_memory() if cuda else t).to(device, non_blocking=cuda)

    return Batch(move(batch.x_c), move(batch.frame), move(batch.owner), move(batch.valid), move(batch.label),
                 batch.num_points)


def draw_batch(pools: list[FramePool], items: list[int], cfg: TemplateConfig,
               generator: torch.Generator) -> Batch:
    """A step's points drawn from the pools of frames ``items`` (near-surface + uniform)."""
    x_c, valid, labels = [], [], []
    for k in items:
        p = pools[k]
        n_glob = len(p.label) - p.num_local
        a = torch.randint(p.num_local, (cfg.points_per_frame,), generator=generator)
        b = p.num_local + torch.randint(max(n_glob, 1), (cfg.global_points_per_frame,),
                                        generator=generator)
        idx = torch.cat([a, b.clamp(max=len(p.label) - 1)])
        x_c.append(p.x_c[idx])
        valid.append(p.valid[idx])
        labels.append(p.label[idx])
    return _flatten(x_c, valid, labels, cfg.prune)


def per_step_batch(frames: list[TrainFrame], items: list[int], sampler: FieldSampler,
                   init_idx: list[int], hands: HandRegions | None, cfg: TemplateConfig,
                   generator: torch.Generator, *, prune: bool = False,
                   device: torch.device | str = "cpu") -> Batch:
    """Fresh points for frames ``items``, labelled and solved now (the published per-step way); the
    points are drawn on the CPU (the same for any device), solved and returned on ``device``.

    All frames' points go through one batched Broyden call, as the pool's do; by default the
    candidates are not pruned (every start is evaluated, with its validity mask), as published;
    ``prune`` keeps the valid de-duplicated ones, as the pruned pool does (for like-for-like timing).
    """
    pts = [sample_points(frames[k], cfg.points_per_frame, cfg.global_points_per_frame, cfg,
                         generator) for k in items]
    labels = [torch.from_numpy(frames[k].occupancy.inside(p.double().numpy())).float().to(device)
              for k, p in zip(items, pts, strict=True)]
    B = torch.stack([frames[k].B for k in items]).to(device)
    x_c, valid = _candidates(torch.stack(pts).to(device), B, sampler, init_idx, hands, cfg)
    if prune:
        valid = deduplicate(x_c, valid, cfg.dedup_distance)
    return _flatten(list(x_c), list(valid), labels, prune=prune)
