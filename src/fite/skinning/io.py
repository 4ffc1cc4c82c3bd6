"""Compact storage of a SkinningField: a coarse grid everywhere plus full-resolution bricks where
the coarse grid is not accurate enough; provenance recorded and checked on load.

Encoding of a (J, R, R, R) field in [0, 1]: the coarse grid is the 4×4×4 block mean (R/4 per axis),
stored as uint16 fixed point; decoding upsamples it trilinearly (cell-centred, as grid_sample). The
grid is cut into 8³ bricks; a brick is stored at full resolution (uint16, error ≤ 1/131070) when any
of its voxels decodes worse than the tolerance of its region: ``tol_near`` for bricks within
``near_distance`` of the body surface (brick-conservative), ``tol_far`` elsewhere. A query is a convex
combination of voxel values, so these voxel bounds bound every query's error.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import scipy.ndimage as ndi
import torch

from fite._util.io import atomic_copy, load_npz, save_npz
from fite.errors import DataError
from fite.skinning.field import SkinningField, field_metadata

FORMAT_VERSION = 1
BRICK = 8
COARSE_FACTOR = 4
QMAX = 65535.0  # uint16 fixed point in [0, 1]
TOL_NEAR = 5e-4  # half of the field's 1e-3 bound within 10 cm, leaving room for float32 round-off
TOL_FAR = 5e-3  # half of the 1e-2 bound elsewhere in the cube
NEAR_DISTANCE = 0.10  # metres


def _quantise(x: np.ndarray) -> np.ndarray:
    return np.round(np.clip(x, 0.0, 1.0) * QMAX).astype(np.uint16)


def _upsample(coarse: np.ndarray, R: int) -> np.ndarray:
    t = torch.from_numpy(coarse.astype(np.float32) / np.float32(QMAX))
    return torch.nn.functional.interpolate(
        t[None], size=(R, R, R), mode="trilinear", align_corners=False
    )[0].numpy()


def _near_bricks(field: SkinningField, surface: np.ndarray, near_distance: float) -> np.ndarray:
    """(nb, nb, nb) bool: bricks that may hold a point within ``near_distance`` of the surface."""
    R = field.resolution
    nb = R // BRICK
    size = field.side / nb
    lower = field.centre.detach().cpu().numpy() - field.side / 2
    idx = np.clip(((surface - lower) / size).astype(np.int64), 0, nb - 1)
    occupied = np.zeros((nb, nb, nb), dtype=bool)
    occupied[idx[:, 2], idx[:, 1], idx[:, 0]] = True
    dist = ndi.distance_transform_edt(~occupied) * size  # centre to centre, metres
    return dist <= near_distance + 2 * np.sqrt(3) * size  # both bricks' half diagonals + a cell


def encode_field(
    field: SkinningField,
    surface: np.ndarray,
    *,
    tol_near: float = TOL_NEAR,
    tol_far: float = TOL_FAR,
    near_distance: float = NEAR_DISTANCE,
) -> dict[str, np.ndarray]:
    """Compact arrays of a field (module docstring); ``surface`` (N, 3) dense surface points."""
    grid = field.grid.detach().cpu().float().numpy()
    J, R = grid.shape[0], grid.shape[-1]
    if R % BRICK:
        raise ValueError(f"resolution {R} is not a multiple of {BRICK}")
    f, Rc = COARSE_FACTOR, R // COARSE_FACTOR
    nb = R // BRICK
    coarse = np.stack(
        [
            _quantise(grid[j].reshape(Rc, f, Rc, f, Rc, f).mean((1, 3, 5)))
            for j in range(J)
        ]
    )
    worst = np.zeros((nb, nb, nb), dtype=np.float32)
    for j in range(J):  # one channel at a time keeps the peak memory at a few grids
        err = np.abs(_upsample(coarse[j : j + 1], R)[0] - grid[j])
        brick_err = err.reshape(nb, BRICK, nb, BRICK, nb, BRICK).max((1, 3, 5))
        np.maximum(worst, brick_err, out=worst)
    tol = np.where(_near_bricks(field, surface, near_distance), tol_near, tol_far)
    ids = np.argwhere(worst > tol)  # (K, 3) z-y-x brick coordinates
    bricks = np.empty((len(ids), J, BRICK, BRICK, BRICK), dtype=np.uint16)
    for k, (bz, by, bx) in enumerate(ids):
        sl = np.s_[:, bz * BRICK : (bz + 1) * BRICK, by * BRICK : (by + 1) * BRICK,
                   bx * BRICK : (bx + 1) * BRICK]
        bricks[k] = _quantise(grid[sl])
    return {"coarse": coarse, "brick_ids": ids.astype(np.int16), "bricks": bricks}


def decode_field(arrays: dict[str, np.ndarray], R: int) -> np.ndarray:
    """(J, R, R, R) float32 grid from ``encode_field``'s arrays."""
    grid = _upsample(arrays["coarse"], R)
    bricks = arrays["bricks"].astype(np.float32) / np.float32(QMAX)
    for k, (bz, by, bx) in enumerate(arrays["brick_ids"].astype(np.int64)):
        grid[:, bz * BRICK : (bz + 1) * BRICK, by * BRICK : (by + 1) * BRICK,
             bx * BRICK : (bx + 1) * BRICK] = bricks[k]
    return grid


def save_skinning_field(
    path: str | os.PathLike, field: SkinningField, surface: np.ndarray, *, settings: dict | None = None
) -> dict[str, float]:
    """Write ``field`` compactly and atomically (npz, no pickle); return size facts.

    Args:
        path: output ``.npz``.
        field: the field to store.
        surface: (N, 3) dense points on the canonical body surface (for the 10 cm region).
        settings: JSON-able solve settings recorded beside the provenance.

    Returns:
        ``{"bricks": K, "brick_fraction": K / nb³, "bytes": file size}``.
    """
    arrays = encode_field(field, surface)
    meta = field_metadata(field)
    meta["format_version"] = np.int64(FORMAT_VERSION)
    meta["settings"] = np.array(json.dumps(settings or {}, sort_keys=True), dtype=np.str_)
    save_npz(path, {**arrays, **meta})
    nb = field.resolution // BRICK
    K = len(arrays["bricks"])
    return {"bricks": K, "brick_fraction": K / nb**3, "bytes": os.path.getsize(path)}


def copy_field(src: str | os.PathLike, dst_dir: str | os.PathLike) -> list[Path]:
    """Copy a solved field (``skinning.npz`` and the ``skinning_*.png`` slices beside it) into another
    subject's artefact folder, atomically: subjects of one body share one solve. Returns the copies."""
    src, dst_dir = Path(src), Path(dst_dir)
    dst_dir.mkdir(parents=True, exist_ok=True)
    out = []
    for path in [src, *sorted(src.parent.glob("skinning_*.png"))]:
        atomic_copy(path, dst_dir / path.name)
        out.append(dst_dir / path.name)
    return out


def read_field_header(path: str | os.PathLike) -> dict:
    """Provenance of a saved field without decoding it (body hash, leg angle, resolution, settings)."""
    z = load_npz(path)
    return {
        "body_hash": str(z["body_hash"]),
        "leg_angle_deg": float(z["leg_angle_deg"]),
        "resolution": int(z["resolution"]),
        "settings": json.loads(str(z["settings"])) if "settings" in z else {},
    }


def load_skinning_field(
    path: str | os.PathLike, *, body=None, leg_angle_deg: float | None = None
) -> SkinningField:
    """Read a field written by ``save_skinning_field``; refuse one made for another body or pose.

    Args:
        path: the ``.npz``.
        body: when given, its ``hash`` must equal the recorded one.
        leg_angle_deg: when given, must equal the recorded canonical leg angle.

    Raises:
        DataError: missing fields, a newer format, or a provenance mismatch (one line).
    """
    path = Path(path)
    z = load_npz(path)
    need = ("coarse", "brick_ids", "bricks", "body_hash", "leg_angle_deg", "canonical_pose",
            "bbox", "resolution", "joint_names")
    missing = [k for k in need if k not in z]
    if missing:
        raise DataError(f"{path}: missing field(s) {', '.join(missing)}; not a fite skinning field")
    if "format_version" in z and int(z["format_version"]) > FORMAT_VERSION:
        raise DataError(f"{path}: format_version {int(z['format_version'])} is newer than this fite")
    stored = str(z["body_hash"])
    if body is not None and body.hash != stored:
        raise DataError(
            f"{path}: field 'body_hash' is {stored} but the body hashes to {body.hash}; "
            "re-run `fite skinning` for this body"
        )
    angle = float(z["leg_angle_deg"])
    if leg_angle_deg is not None and abs(angle - float(leg_angle_deg)) > 1e-9:
        raise DataError(
            f"{path}: field 'leg_angle_deg' is {angle:g} but {float(leg_angle_deg):g} was asked for; "
            "re-run `fite skinning --leg-angle` to match"
        )
    R = int(z["resolution"])
    grid = decode_field(z, R)
    return SkinningField(
        grid=torch.from_numpy(grid),
        bbox=torch.from_numpy(np.asarray(z["bbox"], dtype=np.float64)),
        canonical_pose=torch.from_numpy(np.asarray(z["canonical_pose"], dtype=np.float64)),
        body_hash=stored,
        leg_angle_deg=angle,
        joint_names=tuple(str(s) for s in np.atleast_1d(z["joint_names"])),
    ).validate()
