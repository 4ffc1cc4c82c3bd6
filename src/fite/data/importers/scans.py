"""Import a plain folder of posed scans: ``<stem>.ply|.obj`` meshes + ``<stem>.npz|.json`` poses.

Each mesh is read with trimesh (``process=False``, so vertex order is kept) in world space; its pose
file holds ``pose`` (J, 3) or (J*3,) axis-angle relative to the body's rest pose and ``transl`` (3,),
so that scan ≈ LBS(body, pose) + transl (method §1.3). Open meshes are refused unless ``close`` is
set, in which case oriented points sampled on them are closed by screened Poisson (method §1.4:
stage 1 needs watertight scans).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from fite._util.io import load_npz
from fite.body import SkinnedBody
from fite.data.frame import ScanFrame
from fite.data.importers._layout import (
    DEFAULT_SETTINGS,
    DEFAULT_SPLIT,
    ImportResult,
    ImportSettings,
    SourceFrame,
    SplitSpec,
    write_subject,
)
from fite.data.importers._mesh import closed_mesh
from fite.errors import DataError

MESH_SUFFIXES = (".ply", ".obj")
POSE_SUFFIXES = (".npz", ".json")


def mesh_files(src: str | os.PathLike) -> list[Path]:
    """The ``.ply``/``.obj`` files of ``src`` sorted by name (the sequence order); DataError for a missing
    or empty folder, or a stem with both a .ply and an .obj."""
    src = Path(src)
    if not src.is_dir():
        raise DataError(f"{src}: scan folder not found")
    files = sorted(p for p in src.iterdir() if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
    if not files:
        raise DataError(f"{src}: no .ply or .obj meshes found")
    stems = [p.stem for p in files]
    dup = sorted({s for s in stems if stems.count(s) > 1})
    if dup:
        raise DataError(f"{src}: stems {', '.join(dup)} have both a .ply and an .obj mesh; keep one")
    return files


def list_scan_frames(src: str | os.PathLike) -> list[SourceFrame]:
    """The meshes of ``src`` (sorted by stem), each with its pose file; DataError when one lacks it."""
    frames = []
    for mesh in mesh_files(src):
        poses = [mesh.with_suffix(s) for s in POSE_SUFFIXES if mesh.with_suffix(s).is_file()]
        if not poses:
            raise DataError(
                f"{mesh}: no pose file; expected {mesh.stem}.npz or {mesh.stem}.json beside it "
                "with 'pose' (J, 3) and 'transl' (3,)"
            )
        if len(poses) > 1:
            raise DataError(f"{mesh}: both {poses[0].name} and {poses[1].name} exist; keep one")
        frames.append(SourceFrame(name=mesh.stem, path=mesh))
    return frames


def read_pose_file(path: Path, num_joints: int) -> tuple[np.ndarray, np.ndarray]:
    """(J, 3) pose and (3,) transl from a ``.npz`` or ``.json`` pose file.

    Raises:
        DataError: missing keys, unreadable numbers, wrong shapes, a joint count other than the
            body's, or NaN/Inf.
    """
    if path.suffix.lower() == ".npz":
        z = load_npz(path)
    else:
        try:
            z = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
            raise DataError(f"{path}: not valid JSON ({type(e).__name__}: {e})") from e
        if not isinstance(z, dict):
            raise DataError(f"{path}: expected a JSON object with 'pose' and 'transl'")
    missing = [k for k in ("pose", "transl") if k not in z]
    if missing:
        raise DataError(f"{path}: missing field(s) {', '.join(missing)}; a pose file needs pose, transl")
    try:
        pose = np.asarray(z["pose"], dtype=np.float64)
        transl = np.asarray(z["transl"], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError, OverflowError) as e:
        raise DataError(f"{path}: pose/transl are not numeric arrays ({e})") from e
    if pose.ndim == 1 and pose.size % 3 == 0:
        pose = pose.reshape(-1, 3)
    if pose.ndim != 2 or pose.shape[1] != 3:
        raise DataError(f"{path}: field 'pose' has shape {pose.shape}; expected (J, 3) or (J*3,)")
    if pose.shape[0] != num_joints:
        raise DataError(
            f"{path}: field 'pose' has {pose.shape[0]} joints; expected {num_joints} (the body's "
            "joint count: the pose must be for the body given with --body)"
        )
    if transl.shape != (3,):
        raise DataError(f"{path}: field 'transl' has shape {transl.shape}; expected (3,)")
    if not (np.isfinite(pose).all() and np.isfinite(transl).all()):
        raise DataError(f"{path}: field 'pose' or 'transl' contains NaN or Inf")
    return pose, transl


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices and (F, 3) int64 triangles of a .ply/.obj, vertex order kept.

    trimesh checks a binary PLY's claimed counts against the file's length and reads ASCII rows as
    they come, so a small file claiming a huge count allocates nothing large.

    Raises:
        DataError: an unreadable file, no triangles, NaN/Inf vertices, or faces indexing outside
            the vertices.
    """
    import trimesh

    try:
        mesh = trimesh.load(path, process=False, force="mesh")
        v = np.asarray(mesh.vertices, dtype=np.float64)
        f = np.asarray(mesh.faces, dtype=np.int64)
    except Exception as e:  # trimesh raises many kinds for bad files
        raise DataError(f"{path}: not a readable triangle mesh ({type(e).__name__}: {e})") from e
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise DataError(f"{path}: expected a triangle mesh, got vertices {v.shape}, faces {f.shape}")
    if not np.isfinite(v).all():
        raise DataError(f"{path}: vertices contain NaN or Inf")
    if f.min() < 0 or f.max() >= len(v):
        raise DataError(
            f"{path}: faces index outside the {len(v)} vertices (min {f.min()}, max {f.max()})"
        )
    return v, f


def import_scans(
    src: str | os.PathLike,
    body: SkinnedBody,
    out: str | os.PathLike,
    *,
    frames: slice | None = None,
    split: SplitSpec = DEFAULT_SPLIT,
    settings: ImportSettings = DEFAULT_SETTINGS,
    body_path: str | None = None,
    progress: bool = False,
) -> ImportResult:
    """Import a folder of meshes + pose files into ``out`` (our subject layout).

    Args:
        src: folder with ``<stem>.ply|.obj`` and ``<stem>.npz|.json`` (pose, transl) per frame.
        body: the subject's body; every pose must have its joint count.
        out: the subject folder to write.
        frames: a slice of the sorted frames to import (None: all).
        split: the train/test split.
        settings: point count, seed, Poisson closing, resume/overwrite.
        body_path: where the body came from, for subject.json.
        progress: show a progress bar.

    Raises:
        DataError, MeshError: a missing pose file, a joint-count mismatch, an open mesh without
            ``settings.close``, each naming the source file.
    """
    found = list_scan_frames(src)
    selected = found[frames] if frames is not None else found

    def make_frame(f: SourceFrame, rng) -> tuple[ScanFrame, dict]:
        pose_path = next(f.path.with_suffix(s) for s in POSE_SUFFIXES if f.path.with_suffix(s).is_file())
        pose, transl = read_pose_file(pose_path, body.num_joints)
        v, faces = read_mesh(f.path)
        v, faces, closed = closed_mesh(v, faces, settings=settings, where=str(f.path), rng=rng)
        frame = ScanFrame(pose=pose, transl=transl, scan_v=v, scan_f=faces, name=f.name)
        return frame, {"pose_file": str(pose_path), "closed_by_poisson": closed}

    source = {"importer": "scans", "folder": str(Path(src).resolve()), "body": body_path,
              "frames_found": len(found), "frame_selection": None if frames is None else
              [frames.start, frames.stop, frames.step]}
    return write_subject(out, body, selected, make_frame, split=split, settings=settings,
                         source=source, progress=progress)
