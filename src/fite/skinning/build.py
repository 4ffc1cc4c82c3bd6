"""Stage 0 on a subject folder: solve its body's skinning field once per body and settings, and save it."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fite.data.subject import Subject
from fite.errors import DataError
from fite.geometry.sampling import sample_surface
from fite.skinning.config import SkinningConfig
from fite.skinning.io import read_field_header, save_skinning_field
from fite.skinning.slices import save_slices
from fite.skinning.solver import SolveStats, solve_skinning_field

__all__ = ["SkinningOutcome", "run_skinning", "settings_of", "is_up_to_date"]

SURFACE_POINTS = 200_000
"""Dense surface points that define the stored fine region ("within 10 cm of the body")."""


@dataclass(frozen=True)
class SkinningOutcome:
    """What :func:`run_skinning` did: the field's path, whether it was solved, and the solve's numbers."""

    path: Path
    solved: bool
    stats: SolveStats | None = None
    size: dict | None = None
    slices: tuple[Path, ...] = ()
    num_joints: int = 0
    seconds: float = 0.0


def settings_of(cfg: SkinningConfig) -> dict:
    """The settings that decide whether a stored field is up to date (not memory or backend choices)."""
    d = dataclasses.asdict(cfg)
    for k in ("chunk_channels", "memory_budget_gb", "backend"):
        d.pop(k)
    return d


def is_up_to_date(path: Path, body_hash: str, cfg: SkinningConfig) -> bool:
    """True when ``path`` holds a field of this body made with these settings."""
    if not path.is_file():
        return False
    try:
        head = read_field_header(path)
    except DataError:
        return False
    return head["body_hash"] == body_hash and head["settings"] == settings_of(cfg)


def run_skinning(subject: Subject, cfg: SkinningConfig, *, device: torch.device | None = None, seed: int = 0,
                 fresh: bool = False, progress: bool = True) -> SkinningOutcome:
    """Solve and save ``subject``'s ``fite/skinning.npz`` and its PNG slices; an up-to-date field is kept
    unless ``fresh``."""
    cfg = cfg.validate()
    body = subject.body
    out = subject.skinning_path
    if not fresh and is_up_to_date(out, body.hash, cfg):
        return SkinningOutcome(out, solved=False)
    t0 = time.perf_counter()
    res = solve_skinning_field(body.to(device or torch.device("cpu")), cfg, progress=progress)
    field = res.field.to("cpu")
    v_c = body.posed_vertices(field.canonical_pose).detach().cpu().numpy()
    surface = sample_surface(v_c, body.faces.numpy(), SURFACE_POINTS, rng=seed).points
    size = save_skinning_field(out, field, np.concatenate([v_c, surface]), settings=settings_of(cfg))
    pngs = save_slices(field, v_c, subject.artefact_dir, prefix="skinning")
    return SkinningOutcome(out, solved=True, stats=res.stats, size=size, slices=tuple(pngs),
                           num_joints=field.num_joints, seconds=time.perf_counter() - t0)
