"""Files of stage 2: subject templates (or stand-ins), checkpoints, PLY point clouds and meshes.

Templates come from stage 1 (``data/<subject>/fite/template.npz``, read by ``fite.template.io``) and
are refused when their body hash or canonical leg angle does not match. A *stand-in* template (the
canonical minimal body with area-uniform samples) serves tests and runs made before stage 1 exists.
Checkpoints ``checkpoints/step-000001000.pt`` hold everything needed to resume bit for bit: model
(BN statistics included), features, optimiser, step, RNG states and the current epoch's data order.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np
import torch

from fite._util.checkpoints import checkpoint_mismatch as _mismatch
from fite._util.checkpoints import (
    checkpoint_path,
    latest_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from fite._util.io import atomic_write
from fite.avatar.config import AvatarConfig
from fite.avatar.model import SubjectData, build_subject_data
from fite.body import SkinnedBody
from fite.data import Subject
from fite.errors import DataError
from fite.geometry.sampling import sample_surface
from fite.posmap import published_framing

log = logging.getLogger(__name__)

__all__ = ["standin_template", "load_subject_template", "subject_data", "save_checkpoint",
           "load_checkpoint", "latest_checkpoint", "checkpoint_path", "write_points_ply", "write_mesh",
           "MESH_FORMATS"]

STANDIN = "stand-in"


def standin_template(body: SkinnedBody, num_points: int, *, leg_angle_deg: float = 15.0,
                     seed: int = 0) -> dict[str, np.ndarray]:
    """A template made of the canonical minimal body (for tests and runs without stage 1).

    The mesh is the body posed in the Da-pose with the body's weights; the points are area-uniform
    samples whose weights are the barycentric blend of their face's vertex weights.

    Returns:
        dict with the published template keys plus ``body_hash`` and ``source`` = "stand-in".
    """
    v_c = body.posed_vertices(body.canonical_pose(leg_angle_deg).double()).double().numpy()
    f = body.faces.numpy().astype(np.int64)
    w = body.weights.double().numpy()
    s = sample_surface(v_c, f, num_points, rng=seed)
    w_p = np.einsum("nk,nkj->nj", s.bary, w[f[s.face_idx]])
    return {
        "verts_mesh": v_c, "faces_mesh": f, "weights_mesh": w.astype(np.float32),
        "verts_downsampled": s.points.astype(np.float32), "normals_downsampled": s.normals,
        "weights_downsampled": w_p.astype(np.float32), "body_hash": np.array(body.hash),
        "source": np.array(STANDIN), "leg_angle_deg": np.float64(leg_angle_deg),
    }


def _recorded_leg_angle(z: dict) -> float | None:
    for key in ("field", "settings"):
        if key in z:
            try:
                d = json.loads(str(z[key]))
            except json.JSONDecodeError:
                continue
            if isinstance(d, dict) and "leg_angle_deg" in d:
                return float(d["leg_angle_deg"])
    return float(z["leg_angle_deg"]) if "leg_angle_deg" in z else None


def load_subject_template(subject: Subject, cfg: AvatarConfig, *, stand_in: bool = False,
                          seed: int = 0) -> dict[str, np.ndarray]:
    """The subject's stage-1 template, refused when made for another body or canonical pose.

    Args:
        subject: the subject folder.
        cfg: the avatar config (num_points, leg_angle_deg).
        stand_in: use :func:`standin_template` instead of ``fite/template.npz``.
        seed: sampling seed of a stand-in.

    Raises:
        DataError: missing template, body-hash or leg-angle mismatch, too few points.
    """
    body = subject.body
    if stand_in:
        return standin_template(body, cfg.num_points, leg_angle_deg=cfg.leg_angle_deg, seed=seed)
    from fite.template.io import load_template

    path = subject.template_path
    if not path.is_file():
        raise DataError(f"{path}: file not found; run `fite template {subject.root}` first "
                        "(or pass --stand-in to train on the minimal body)")
    z = dict(load_template(path, body=body))
    angle = _recorded_leg_angle(z)
    if angle is not None and abs(angle - cfg.leg_angle_deg) > 1e-9:
        raise DataError(f"{path}: field 'leg_angle_deg' is {angle:g} but the avatar config has "
                        f"{cfg.leg_angle_deg:g}; re-run `fite template` or change leg_angle_deg")
    return z


def subject_data(name: str, body: SkinnedBody, tpl: dict, cfg: AvatarConfig, *,
                 where: str = "template") -> SubjectData:
    """SubjectData of a template dict, keeping the first ``cfg.num_points`` points.

    The published ``verts_downsampled`` are farthest-point samples, so a prefix is still spread out.
    """
    if str(tpl.get("body_hash", body.hash)) != body.hash:
        raise DataError(f"{where}: field 'body_hash' is {tpl['body_hash']} but the body hashes to "
                        f"{body.hash}; re-run `fite template`")
    n_avail = len(tpl["verts_downsampled"])
    if n_avail < cfg.num_points:
        raise DataError(f"{where}: field 'verts_downsampled' has {n_avail} points; the config needs "
                        f"num_points={cfg.num_points} (lower it with --set num_points=...)")
    k = cfg.num_points
    t = {key: torch.as_tensor(np.asarray(tpl[key])) for key in (
        "verts_mesh", "faces_mesh", "weights_mesh", "verts_downsampled", "normals_downsampled",
        "weights_downsampled")}
    return build_subject_data(
        name, body, t["verts_mesh"], t["faces_mesh"], t["weights_mesh"],
        t["verts_downsampled"][:k].float(), t["normals_downsampled"][:k].float(),
        t["weights_downsampled"][:k].float(), size=cfg.posmap_size, leg_angle_deg=cfg.leg_angle_deg,
        framing=published_framing() if cfg.posmap_framing == "published" else None)


# ----------------------------------------------------------------------------------- checkpoints
CHECKPOINT_KEYS = ("model", "features", "optimiser", "step", "seed", "torch_rng", "data_order", "subjects",
                   "config", "history")


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read an avatar checkpoint with ``torch.load(weights_only=True)`` (no code is unpickled)."""
    blob = read_checkpoint(path)
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(blob, dict) or k not in blob]
    if missing:
        raise DataError(f"{path}: not a fite avatar checkpoint (missing {', '.join(missing)})")
    if not isinstance(blob["model"], dict) or not isinstance(blob["features"], torch.Tensor) \
            or blob["features"].ndim not in (3, 4):
        raise DataError(f"{path}: not a fite avatar checkpoint ('model' must map names to tensors and "
                        "'features' be an (S, C, N) or (S, C, H, W) tensor)")
    return blob


def checkpoint_mismatch(path: str | os.PathLike, e: Exception) -> DataError:
    """The error for a checkpoint whose tensors do not fit the configured networks."""
    return _mismatch(path, e, fits="the configured networks", otherwise="start a new run")


def load_model(model: torch.nn.Module, blob: dict, path: str | os.PathLike) -> None:
    """``model.load_state_dict(blob["model"])``; a checkpoint of another configuration is a DataError."""
    try:
        model.load_state_dict(blob["model"])
    except (KeyError, RuntimeError, TypeError, ValueError) as e:
        raise checkpoint_mismatch(path, e) from e


# ----------------------------------------------------------------------------------- point clouds
def write_points_ply(path: str | os.PathLike, x: np.ndarray, n: np.ndarray) -> None:
    """Binary little-endian PLY of points with normals (x, y, z, nx, ny, nz float32), atomically."""
    x = np.asarray(x, dtype=np.float32)
    n = np.asarray(n, dtype=np.float32)
    if x.shape != n.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"write_points_ply: points {x.shape} and normals {n.shape}; expected (N, 3)")
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(x)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property float nx\nproperty float ny\nproperty float nz\nend_header\n")
    with atomic_write(path) as f:
        f.write(header.encode("ascii"))
        f.write(np.concatenate([x, n], axis=1).astype("<f4").tobytes())


def read_points_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a PLY written by :func:`write_points_ply` → points (N, 3), normals (N, 3)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    head = data[:end].decode("ascii").split("\n")
    count = int(next(line.split()[2] for line in head if line.startswith("element vertex")))
    arr = np.frombuffer(data[end:], dtype="<f4", count=count * 6).reshape(count, 6)
    return arr[:, :3].copy(), arr[:, 3:].copy()


MESH_FORMATS = ("ply", "obj", "glb")
"""Triangle-mesh file types :func:`write_mesh` writes (trimesh's exporters)."""


def write_mesh(path: str | os.PathLike, v: np.ndarray, f: np.ndarray, *, file_type: str = "ply") -> None:
    """A triangle mesh, (V, 3) vertices and (F, 3) faces, as binary PLY, OBJ or binary glTF, atomically.

    The vertices are written in their order and none are merged, so every format holds the same V.
    """
    import trimesh

    if file_type not in MESH_FORMATS:
        raise ValueError(f"write_mesh: file type {file_type!r}; expected one of {', '.join(MESH_FORMATS)}")
    data = trimesh.Trimesh(np.asarray(v), np.asarray(f), process=False).export(file_type=file_type)
    with atomic_write(path) as fh:
        fh.write(data.encode("utf-8") if isinstance(data, str) else data)
