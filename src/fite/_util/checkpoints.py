"""Checkpoints of the training stages: ``checkpoints/step-NNNNNNNNN.pt`` in a run folder.

A checkpoint is a dict of tensors, numbers and strings written atomically with ``torch.save`` and read
with ``torch.load(weights_only=True)``, so reading one unpickles no code. :func:`train_state` and
:func:`restore_train_state` hold the part both stages share (model, optimiser, torch's RNG); each
stage adds its own entries (features, generators, data order, loss history, config).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import torch

from fite._util.io import atomic_write
from fite.errors import DataError

__all__ = ["checkpoint_path", "latest_checkpoint", "save_checkpoint", "read_checkpoint",
           "checkpoint_mismatch", "train_state", "restore_train_state", "rows_tensor"]


def checkpoint_path(run_dir: str | os.PathLike, step: int) -> Path:
    """``run_dir/checkpoints/step-{step:09d}.pt``."""
    return Path(run_dir) / "checkpoints" / f"step-{step:09d}.pt"


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """The checkpoint of the highest step in ``run_dir`` (the zero-padded names sort by step), or None."""
    paths = sorted((Path(run_dir) / "checkpoints").glob("step-*.pt"))
    return paths[-1] if paths else None


def save_checkpoint(run_dir: str | os.PathLike, blob: dict) -> Path:
    """Write ``blob`` (tensors, ints, strings, dicts of those) to the checkpoint of ``blob["step"]`` atomically."""
    path = checkpoint_path(run_dir, int(blob["step"]))
    with atomic_write(path) as f:
        torch.save(blob, f)
    return path


def read_checkpoint(path: str | os.PathLike) -> object:
    """``torch.load(path, weights_only=True)`` onto the CPU; a missing, truncated or foreign file is a DataError."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: checkpoint not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated or foreign file; weights_only refuses code
        raise DataError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from e


def checkpoint_mismatch(path: str | os.PathLike, e: Exception, *, fits: str, otherwise: str) -> DataError:
    """The error for a checkpoint whose tensors do not fit ``fits`` (e.g. "the configured networks")."""
    first = " ".join(str(e).split())[:300]
    return DataError(f"{path}: the checkpoint does not fit {fits} ({type(e).__name__}: {first}); "
                     f"use the settings it was trained with, or {otherwise}")


def train_state(model: torch.nn.Module, optimiser: torch.optim.Optimizer) -> dict:
    """The checkpoint entries ``model``, ``optimiser`` (state dicts) and ``torch_rng`` (torch's global RNG)."""
    return {"model": model.state_dict(), "optimiser": optimiser.state_dict(),
            "torch_rng": torch.get_rng_state()}


def restore_train_state(blob: dict, model: torch.nn.Module, optimiser: torch.optim.Optimizer) -> None:
    """Load the entries of :func:`train_state` back in place (KeyError, RuntimeError... when they do not fit)."""
    model.load_state_dict(blob["model"])
    optimiser.load_state_dict(blob["optimiser"])
    torch.set_rng_state(blob["torch_rng"])


def rows_tensor(rows: Sequence[Sequence[float]], width: int | None = None) -> torch.Tensor:
    """Per-step rows (a loss history) as a float64 tensor; with ``width``, shaped (-1, width) even when empty."""
    t = torch.tensor(rows, dtype=torch.float64)
    return t if width is None else t.reshape(-1, width)
