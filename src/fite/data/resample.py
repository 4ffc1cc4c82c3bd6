"""Resample ``scan_pc``/``scan_n`` of every frame on its scan mesh, so all frames share one point count."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fite._util.io import load_npz, save_npz
from fite.data.subject import SPLITS
from fite.errors import DataError
from fite.geometry.sampling import sample_surface


def resample_points(
    root: str | os.PathLike, num_points: int, *, seed: int = 0, progress: bool = False
) -> int:
    """Rewrite scan_pc/scan_n of every frame that has a scan mesh with ``num_points`` area-uniform samples.

    Each frame is rewritten atomically with its other fields unchanged; frame i of the sorted list of
    all frames uses seed ``seed + i``. Returns the number of frames rewritten.

    Raises:
        DataError: a frame has points but no mesh to resample them on (nothing is written for it;
            frames already rewritten stay rewritten, which is safe since each is complete).
    """
    if num_points <= 0:
        raise DataError(f"--resample-points must be positive, got {num_points}")
    root = Path(root)
    paths = [p for s in SPLITS for p in sorted((root / s).glob("*.npz"))]
    done = 0
    for i, path in enumerate(tqdm(paths, desc="resample", disable=not progress)):
        z = load_npz(path)
        if "scan_v" not in z or "scan_f" not in z:
            if "scan_pc" in z:
                raise DataError(f"{path}: has scan_pc but no scan_v/scan_f to resample on")
            continue
        s = sample_surface(z["scan_v"], z["scan_f"], num_points, rng=seed + i)
        z["scan_pc"] = s.points.astype(np.float32)
        z["scan_n"] = s.normals.astype(np.float32)
        save_npz(path, z)
        done += 1
    return done
