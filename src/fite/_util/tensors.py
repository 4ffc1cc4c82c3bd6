"""Generic helpers for frozen dataclasses of tensors."""

from __future__ import annotations

import dataclasses
from typing import TypeVar

import torch

T = TypeVar("T")


def dataclass_to(
    obj: T, device: torch.device | str | None = None, dtype: torch.dtype | None = None
) -> T:
    """Move every tensor field of a frozen dataclass; floating fields also take ``dtype``.

    Returns ``obj`` itself when nothing changes, like ``Tensor.to``.
    """
    changes = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if not isinstance(v, torch.Tensor):
            continue
        new = v.to(device=device) if device is not None else v
        if dtype is not None and new.dtype.is_floating_point:
            new = new.to(dtype)
        if new is not v:
            changes[f.name] = new
    return dataclasses.replace(obj, **changes) if changes else obj
