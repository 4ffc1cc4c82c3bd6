"""The scan frame format: one npz per frame with FITE's field names (method §1.4).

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

from fite._util.checks import check_finite, check_shape
from fite._util.io import load_npz, save_npz
from fite.errors import DataError, ShapeError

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


def _read_field(key: str, value, where: str) -> np.ndarray:
    """``value`` coerced to the field's dtype; strings, objects, complex, float faces are refused."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as e:  # ragged or otherwise non-array input
        raise DataError(f"{where}: field {key!r} cannot be read as an array ({e})") from e
    kinds, expected = ("iu", "int") if key == "scan_f" else ("biuf", "float")
    if arr.dtype.kind not in kinds:
        raise ShapeError(f"{where}: field {key!r} has dtype {arr.dtype}; expected {expected}")
    with np.errstate(over="ignore"):  # values beyond float32 become inf, which is refused later
        return _coerce(key, arr)


def _check_scan(values: dict[str, np.ndarray], where: str) -> None:
    """Shapes (N, 3), finiteness, face indices and one normal per point, for the scan fields given."""
    dims: dict[str, int] = {}
    for key, dim in (("scan_v", "Nv"), ("scan_f", "Nf"), ("scan_pc", "Np"), ("scan_n", "Np")):
        if key in values:
            check_shape(key, values[key], f"{dim} 3", dims=dims, where=where)
            if key != "scan_f":
                check_finite(key, values[key], where=where)
            if len(values[key]) == 0:
                raise DataError(f"{where}: field {key!r} is empty; expected at least one row")
    if "scan_v" in values and "scan_f" in values:
        f, nv = values["scan_f"], len(values["scan_v"])
        if f.min() < 0 or f.max() >= nv:
            raise DataError(
                f"{where}: field 'scan_f' indexes outside [0, {nv}) (min {f.min()}, max {f.max()})"
            )


def frame_from_arrays(
    arrays: dict, *, name: str = "", where: str = "frame", num_joints: int | None = None
) -> ScanFrame:
    """Build a ScanFrame from a dict of arrays; ``pose`` (J*3,) is reshaped to (J, 3).

    Checks what every use of a frame relies on: dtypes, shapes, finiteness, face indices, one normal
    per point and, given ``num_joints``, the body's joint count. Unit normals, closed meshes and one
    point count across frames are left to :mod:`fite.data.check`.

    Raises:
        DataError: a missing field, unreadable numbers, a bad pose/transl shape, an empty scan
            field, face indices outside the vertices.
        ShapeError: a wrong dtype, a scan field not (N, 3), points and normals of different counts,
            or a pose for another joint count than ``num_joints``.
        NonFiniteError: NaN or Inf in pose, transl, scan vertices, points or normals.
    """
    for key in POSE_FIELDS:
        if key not in arrays:
            raise DataError(f"{where}: missing field {key!r}; every frame needs pose and transl")
    values = {k: _read_field(k, arrays[k], where) for k in ALL_FIELDS if k in arrays}
    pose = values["pose"]
    if pose.ndim == 1 and pose.size % 3 == 0:
        values["pose"] = pose = pose.reshape(-1, 3)
    elif pose.ndim != 2 or pose.shape[1] != 3:
        raise DataError(f"{where}: field 'pose' has shape {pose.shape}; expected (J, 3) or (J*3,)")
    if len(pose) == 0:
        raise DataError(f"{where}: field 'pose' is empty; expected (J, 3) with J >= 1")
    if num_joints is not None and len(pose) != num_joints:
        raise ShapeError(
            f"{where}: field 'pose' has {len(pose)} joints; expected {num_joints} "
            "(the body's joint count)"
        )
    if values["transl"].shape != (3,):
        raise DataError(
            f"{where}: field 'transl' has shape {values['transl'].shape}; expected (3,)"
        )
    check_finite("pose", pose, where=where)
    check_finite("transl", values["transl"], where=where)
    _check_scan(values, where)
    return ScanFrame(**values, name=name)


def read_frame(
    path: str | os.PathLike,
    *,
    needs: Iterable[str] = POSE_FIELDS,
    num_joints: int | None = None,
) -> ScanFrame:
    """Read one frame npz (no pickle); every field in ``needs`` must be present.

    Args:
        path: the frame file.
        needs: fields that must be present.
        num_joints: the body's joint count, which ``pose`` must have (None: not checked).

    Raises:
        DataError, ShapeError, NonFiniteError: see :func:`frame_from_arrays`; DataError also for a
            missing or corrupt file or a missing field.
    """
    path = Path(path)
    z = load_npz(path)
    missing = [k for k in needs if k not in z]
    if missing:
        raise DataError(
            f"{path}: missing field(s) {', '.join(missing)}; needed: {', '.join(needs)}"
        )
    return frame_from_arrays(z, name=path.stem, where=str(path), num_joints=num_joints)


def write_frame(path: str | os.PathLike, frame: ScanFrame) -> None:
    """Write a frame npz atomically with FITE's field names (absent fields are left out)."""
    arrays = {}
    for f in fields(frame):
        value = getattr(frame, f.name)
        if f.name != "name" and value is not None:
            arrays[f.name] = _coerce(f.name, value)
    save_npz(path, arrays)
