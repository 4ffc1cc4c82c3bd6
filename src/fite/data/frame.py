"""The scan frame format: one npz per frame with FITE's field names (method §1.4, DESIGN layout).

``pose`` (J, 3) or (J*3,) axis-angle relative to the body's rest pose, ``transl`` (3,), the closed scan
mesh ``scan_v`` (Nv, 3) / ``scan_f`` (Nf, 3) and surface samples ``scan_pc`` / ``scan_n`` (Np, 3).
Scans are in world space: scan ≈ LBS(body, pose) + transl. Arrays are numpy: frames feed KD-trees,
winding numbers and Poisson, which work on numpy.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from fite._util.io import load_npz, save_npz
from fite.errors import DataError

SCAN_MESH_FIELDS = ("scan_v", "scan_f")
SCAN_POINT_FIELDS = ("scan_pc", "scan_n")
POSE_FIELDS = ("pose", "transl")
ALL_FIELDS = POSE_FIELDS + SCAN_MESH_FIELDS + SCAN_POINT_FIELDS
NEEDS = {
    "pose": POSE_FIELDS,
    "template": POSE_FIELDS + SCAN_MESH_FIELDS,  # stage 1 needs closed meshes
    "avatar": POSE_FIELDS + SCAN_POINT_FIELDS,  # stage 2 training needs points + normals
    "evaluate": POSE_FIELDS + SCAN_MESH_FIELDS,
}


@dataclass(frozen=True)
class ScanFrame:
    """One posed frame of a subject (world space, metres).

    Attributes:
        pose: (J, 3) float64 axis-angle local rotations relative to the body's rest pose.
        transl: (3,) float64 translation.
        scan_v: (Nv, 3) float64 closed scan mesh vertices, or None.
        scan_f: (Nf, 3) int64 scan faces, or None.
        scan_pc: (Np, 3) float32 points sampled on the scan, or None.
        scan_n: (Np, 3) float32 unit normals at scan_pc, or None.
        name: the frame's name (file stem).
    """

    pose: np.ndarray
    transl: np.ndarray
    scan_v: np.ndarray | None = None
    scan_f: np.ndarray | None = None
    scan_pc: np.ndarray | None = None
    scan_n: np.ndarray | None = None
    name: str = ""

    @property
    def has_mesh(self) -> bool:
        return self.scan_v is not None and self.scan_f is not None

    @property
    def has_points(self) -> bool:
        return self.scan_pc is not None and self.scan_n is not None

    def without_scan(self) -> ScanFrame:
        return replace(self, scan_v=None, scan_f=None, scan_pc=None, scan_n=None)


def _coerce(key: str, value: np.ndarray) -> np.ndarray:
    if key == "scan_f":
        return np.asarray(value).astype(np.int64, copy=False)
    if key in ("scan_pc", "scan_n"):
        return np.asarray(value, dtype=np.float32)
    return np.asarray(value, dtype=np.float64)


def frame_from_arrays(arrays: dict, *, name: str = "", where: str = "frame") -> ScanFrame:
    """Build a ScanFrame from a dict of arrays; ``pose`` (J*3,) is reshaped to (J, 3).

    Only dtype coercion happens here; full validation is :mod:`fite.data.check`.
    """
    for key in POSE_FIELDS:
        if key not in arrays:
            raise DataError(f"{where}: missing field {key!r}; every frame needs pose and transl")
    try:
        values = {k: _coerce(k, arrays[k]) for k in ALL_FIELDS if k in arrays}
    except (TypeError, ValueError) as e:
        raise DataError(f"{where}: fields cannot be read as numbers ({e})") from e
    pose = values["pose"]
    if pose.ndim == 1 and pose.size % 3 == 0:
        values["pose"] = pose.reshape(-1, 3)
    elif pose.ndim != 2 or pose.shape[1] != 3:
        raise DataError(f"{where}: field 'pose' has shape {pose.shape}; expected (J, 3) or (J*3,)")
    if values["transl"].shape != (3,):
        raise DataError(
            f"{where}: field 'transl' has shape {values['transl'].shape}; expected (3,)"
        )
    return ScanFrame(**values, name=name)


def read_frame(path: str | os.PathLike, *, needs: Iterable[str] = POSE_FIELDS) -> ScanFrame:
    """Read one frame npz (no pickle); every field in ``needs`` must be present.

    Raises:
        DataError: missing or corrupt file, missing field, unreadable numbers.
    """
    path = Path(path)
    z = load_npz(path)
    missing = [k for k in needs if k not in z]
    if missing:
        raise DataError(
            f"{path}: missing field(s) {', '.join(missing)}; needed: {', '.join(needs)}"
        )
    return frame_from_arrays(z, name=path.stem, where=str(path))


def write_frame(path: str | os.PathLike, frame: ScanFrame) -> None:
    """Write a frame npz atomically with FITE's field names (absent fields are left out)."""
    arrays = {}
    for f in fields(frame):
        value = getattr(frame, f.name)
        if f.name != "name" and value is not None:
            arrays[f.name] = _coerce(f.name, value)
    save_npz(path, arrays)
