"""The three things ``fite view`` opens, each made into a :class:`~fite.viewer.scene.ViewerScene`:
a trained run (the avatar animated by a motion), a subject folder (its scans) and a folder of PLY
point clouds or meshes (e.g. ``fite animate``'s output). :func:`path_kind` tells them apart.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from fite.errors import ConfigError, DataError
from fite.viewer.scene import MeshTrack, ViewerScene, spread_indices

log = logging.getLogger(__name__)

__all__ = ["KINDS", "path_kind", "run_scene", "subject_scene", "ply_scene", "load_scene"]

KINDS = ("run", "subject", "ply")
POSE_CHUNK = 16  # frames per LBS call of the naked body
PREDICT_CHUNK = 32  # frames per step of the progress bar of a run's predictions
SUBJECT_FPS = 10.0  # playback rate of a subject's scans and of a PLY folder (fite animate's GIF rate)


def _ply_files(folder: Path) -> list[Path]:
    """The folder's PLY files in name order; ``fite animate``'s ``*_poisson.ply`` meshes are left out
    when the point clouds they were made from are there too."""
    files = sorted(p for p in folder.glob("*.ply") if p.is_file())
    clouds = [p for p in files if not p.stem.endswith("_poisson")]
    return clouds or files


def path_kind(path: Path) -> str:
    """"run" (a ``config.yaml``), "subject" (a ``body.npz``) or "ply" (PLY files) for a folder.

    Raises:
        DataError: for anything else, naming what was looked for.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: not found; expected a run folder, a subject folder or a folder of PLY files")
    if path.is_dir():
        if (path / "config.yaml").is_file():
            return "run"
        if (path / "body.npz").is_file():
            return "subject"
        if _ply_files(path):
            return "ply"
    raise DataError(f"{path}: not a run folder (config.yaml), a subject folder (body.npz) or a folder of "
                    ".ply files; nothing to view")


def _posed_body(body, poses: torch.Tensor, transl: torch.Tensor) -> MeshTrack:
    """The naked body posed by LBS per frame, translation added (as ``fite evaluate``'s minimal body)."""
    parts = []
    with torch.no_grad():
        for i in range(0, len(poses), POSE_CHUNK):
            v = body.posed_vertices(poses[i:i + POSE_CHUNK].double()) + transl[i:i + POSE_CHUNK, None].double()
            parts.append(v.float().cpu().numpy())
    return MeshTrack(list(np.concatenate(parts)), body.faces.cpu().numpy())


def _scan_points(frame) -> tuple[np.ndarray | None, np.ndarray | None]:
    """A frame's scan as (points, normals) float32, world frame: the surface samples, or else the
    mesh's vertices with their normals; (None, None) for a frame without a scan."""
    from fite.geometry.mesh import vertex_normals

    if frame.scan_pc is not None:
        n = frame.scan_n.astype(np.float32) if frame.scan_n is not None else None
        return frame.scan_pc.astype(np.float32), n
    if frame.scan_v is not None:
        n = vertex_normals(frame.scan_v, frame.scan_f) if frame.scan_f is not None else None
        return frame.scan_v.astype(np.float32), None if n is None else n.astype(np.float32)
    return None, None


def _predict_all(model, g, sd, poses: torch.Tensor, transl: torch.Tensor, *, batch_size: int, base: bool,
                 progress: bool) -> tuple[np.ndarray, np.ndarray]:
    """(T, N, 3) points and normals of every pose, PREDICT_CHUNK frames at a time (a progress bar)."""
    from tqdm import tqdm

    from fite.avatar.animate import predict

    xs, ns = [], []
    for i in tqdm(range(0, len(poses), PREDICT_CHUNK), disable=not progress or len(poses) <= PREDICT_CHUNK,
                  desc="fite view: base" if base else "fite view", unit="chunk"):
        out = predict(model, g, sd, poses[i:i + PREDICT_CHUNK], transl[i:i + PREDICT_CHUNK],
                      batch_size=batch_size, base=base)
        xs.append(out.x.cpu().numpy())
        ns.append(out.n.cpu().numpy())
    return np.concatenate(xs), np.concatenate(ns)


def run_scene(run_dir: str | Path, *, subject: str | None = None, motion: str | None = None,
              frames: int | None = None, batch_size: int = 4, progress: bool = False) -> ViewerScene:
    """A trained run's avatar animated by ``motion`` (default: the subject's test split, with its
    scans), every frame predicted here: points and normals, the base output, the canonical template
    and the posed naked body.

    Args:
        run_dir: ``runs/<name>``.
        subject: a trained or fitted subject (default: the run's first).
        motion: X.bvh, X.npz or a procedural motion name, as ``fite animate --motion``.
        frames: that many frames spread over the motion (default all).
    """
    from fite.api import Run
    from fite.data import read_frame

    if frames is not None and frames < 0:
        spread_indices(0, frames)  # the one-line error for a negative count
    run = Run(run_dir)
    name = subject or run.subjects[0]
    sd, g, subj = run.resolve(name)
    m = run.motion(name, motion, frames=frames)  # what fite animate poses
    model, idx, poses, transl = run.model, m.frames, m.poses, m.transl
    scans = None
    if motion is None:
        paths = subj.frame_paths("test")
        fr = [read_frame(paths[i], num_joints=subj.num_joints) for i in idx]
        scans = [_scan_points(f)[0] for f in fr]
        names = tuple(f"test/{f.name}" for f in fr)
        what = "test split"
    else:
        names = tuple(f"frame {int(i)}" for i in idx)
        what = Path(str(motion)).stem if Path(str(motion)).suffix else str(motion)
    fps = m.fps
    if len(idx) > 1:
        fps = fps / max(1, int(np.median(np.diff(idx))))
    x, n = _predict_all(model, g, sd, poses, transl, batch_size=batch_size, base=False, progress=progress)
    bx, bn = _predict_all(model, g, sd, poses, transl, batch_size=batch_size, base=True, progress=progress)
    return ViewerScene(
        title=f"{run.path.name}: {name}, {what}, {len(idx)} frames, {x.shape[1]} points",
        frame_names=names, fps=float(min(fps, 30.0)), points=list(x), normals=list(n), scans=scans,
        base=list(bx), base_normals=list(bn), template=sd.points.detach().cpu().numpy().astype(np.float32),
        body=_posed_body(sd.body, poses, transl)).validate()


def subject_scene(subject_dir: str | Path, *, frames: int | None = None) -> ViewerScene:
    """A subject folder's scans, split after split (train, test, extrapolation), with the naked body
    posed by each frame's pose."""
    from fite.data import SPLITS, Subject, read_frame

    subj = Subject(subject_dir)
    paths = [(s, p) for s in SPLITS for p in subj.frame_paths(s)]
    if not paths:
        raise DataError(f"{subj.root}: no frames in {', '.join(SPLITS)}; nothing to view")
    idx = spread_indices(len(paths), frames)
    fr = [read_frame(paths[i][1], num_joints=subj.num_joints) for i in idx]
    scans = [_scan_points(f) for f in fr]
    missing = [f.name for f, (p, _) in zip(fr, scans, strict=True) if p is None]
    if missing:
        raise DataError(f"{subj.root}: frame(s) {', '.join(missing[:5])} hold no scan (scan_pc or scan_v)")
    poses = torch.as_tensor(np.stack([f.pose for f in fr]))
    transl = torch.as_tensor(np.stack([f.transl for f in fr]))
    return ViewerScene(
        title=f"{subj.name}: {len(idx)} scans", frame_names=tuple(f"{paths[i][0]}/{f.name}" for i, f in
                                                              zip(idx, fr, strict=True)),
        fps=SUBJECT_FPS, points=[p for p, _ in scans], normals=[n for _, n in scans],
        body=_posed_body(subj.body, poses, transl)).validate()


def ply_scene(folder: str | Path, *, frames: int | None = None) -> ViewerScene:
    """A folder of PLY point clouds or meshes, in name order, as a sequence: the points (a mesh's
    vertices, with its vertex normals) and, for meshes, the surface."""
    from fite.geometry.mesh import vertex_normals
    from fite.viz.commands import load_item

    folder = Path(folder)
    files = _ply_files(folder)
    if not files:
        raise DataError(f"{folder}: no .ply files")
    files = [files[i] for i in spread_indices(len(files), frames)]
    items = [load_item(p) for p in files]
    meshes = [it.faces is not None for it in items]
    if any(meshes) and not all(meshes):
        log.warning("%s: some PLY files are meshes and some point clouds; only the meshes get a surface",
                    folder)
    normals = [it.normals if it.faces is None else vertex_normals(it.vertices, it.faces) for it in items]
    surface = None
    if any(meshes):
        empty = np.zeros((0, 3), np.int64)
        surface = MeshTrack([it.vertices.astype(np.float32) for it in items],
                            [it.faces if it.faces is not None else empty for it in items])
    return ViewerScene(
        title=f"{folder.name}: {len(items)} PLY files", frame_names=tuple(p.stem for p in files),
        fps=SUBJECT_FPS, points=[it.vertices.astype(np.float32) for it in items],
        normals=[None if n is None else n.astype(np.float32) for n in normals], surface=surface).validate()


def load_scene(path: str | Path, *, subject: str | None = None, motion: str | None = None,
               frames: int | None = None, progress: bool = False) -> ViewerScene:
    """The scene of whatever ``path`` is (:func:`path_kind`); ``subject`` and ``motion`` apply to a run."""
    kind = path_kind(Path(path))
    if kind != "run" and (subject is not None or motion is not None):
        raise ConfigError(f"{path}: --subject and --motion apply to a run folder; this is a {kind} folder")
    if kind == "run":
        return run_scene(path, subject=subject, motion=motion, frames=frames, progress=progress)
    if kind == "subject":
        return subject_scene(path, frames=frames)
    return ply_scene(path, frames=frames)
