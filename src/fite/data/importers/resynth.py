"""Import POP's packed ReSynth frames (method §7.2): scan points + normals and the posed SMPL-X body.

Each source npz holds ``scan_pc`` (N, 3), ``scan_n`` (N, 3), ``body_verts`` (V, 3: the posed minimal
SMPL-X body in world space), ``scan_name`` and keys fite ignores (``posmap*``, ``vtransf``). Folders
``train/``, ``test/`` (and ``val/``, imported as train) under the source keep POP's split by default.
The points are closed into a mesh by screened Poisson. Poses come either from released SMPL-X
parameter files (``--params``) or from a fit of the user's SMPL-X model to ``body_verts``
(:mod:`fite.data.importers.fit`). Either way the error between the fite body (pure LBS: SMPL-X's
pose blend shapes are not modelled) and ``body_verts`` is measured and stored in subject.json.
"""

from __future__ import annotations

import logging
import os
import zipfile
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from fite.body import SkinnedBody, SmplModel, body_from_smpl, read_smpl_model
from fite.data.frame import ScanFrame
from fite.data.importers._layout import (
    DEFAULT_SETTINGS,
    SOURCE_SPLIT,
    ImportResult,
    ImportSettings,
    SourceFrame,
    SplitSpec,
    write_subject,
)
from fite.data.importers._mesh import poisson_points
from fite.data.importers.fit import DEFAULT_FIT, FitSettings, fit_poses
from fite.errors import DataError

log = logging.getLogger(__name__)

SOURCE_SPLITS = {"train": "train", "val": "train", "test": "test"}
# Extra pose keys of SMPL-H/SMPL-X parameter files after global_orient and body_pose, by model kind.
EXTRA_POSE_KEYS = {
    "smpl": (),
    "smplh": (("left_hand_pose", 15), ("right_hand_pose", 15)),
    "smplx": (("jaw_pose", 1), ("leye_pose", 1), ("reye_pose", 1), ("left_hand_pose", 15),
              ("right_hand_pose", 15)),
}


def read_npz_keys(path: Path, keys: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict:
    """Only ``keys`` (+ present ``optional`` keys) of an npz, without pickle; other keys are not read."""
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise DataError(f"{path}: missing field(s) {', '.join(missing)}; expected {', '.join(keys)}")
            out = {}
            for k in keys + tuple(k for k in optional if k in z.files):
                try:
                    out[k] = z[k]
                except ValueError as e:
                    raise DataError(f"{path}: field {k!r} needs pickle to load; expected a plain array") from e
            return out
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise DataError(f"{path}: not a readable npz file ({type(e).__name__}: {e})") from e


def _frame_name(path: Path, z: dict) -> str:
    name = str(np.asarray(z["scan_name"]).reshape(-1)[0]) if "scan_name" in z else path.stem
    name = Path(name).name
    for ext in (".npz", ".ply", ".obj", ".pkl"):
        name = name[: -len(ext)] if name.lower().endswith(ext) else name
    return name or path.stem


def list_resynth_frames(src: str | os.PathLike) -> list[SourceFrame]:
    """Packed frames under ``src`` (its train/val/test folders, or ``src`` itself), sorted."""
    src = Path(src)
    if not src.is_dir():
        raise DataError(f"{src}: ReSynth folder not found")
    groups = [(src / d, s) for d, s in SOURCE_SPLITS.items() if (src / d).is_dir()] or [(src, None)]
    frames = []
    for folder, split in groups:
        for path in sorted(folder.glob("*.npz")):
            z = read_npz_keys(path, (), ("scan_name",))
            frames.append(SourceFrame(name=_frame_name(path, z), path=path, source_split=split))
    if not frames:
        raise DataError(f"{src}: no .npz frames found (looked in {', '.join(str(g[0]) for g in groups)})")
    return frames


def _read_params_file(path: Path) -> dict:
    if path.suffix == ".npz":
        return read_npz_keys(path, (), ("global_orient", "body_pose", "transl", "betas") + tuple(
            k for k, _ in EXTRA_POSE_KEYS["smplx"]))
    from fite.body.smpl import (
        read_safe_pickle,  # the restricted unpickler: arrays only, runs no code
    )

    return read_safe_pickle(path)


def read_params(params_dir: Path, frame: SourceFrame, model: SmplModel) -> tuple[np.ndarray, ...]:
    """(J, 3) pose, (3,) transl and (S,) betas of one frame from ``<params_dir>/<name>.npz|.pkl``."""
    cands = [params_dir / f"{stem}{ext}" for stem in (frame.name, frame.path.stem)
             for ext in (".npz", ".pkl")]
    path = next((c for c in cands if c.is_file()), None)
    if path is None:
        raise DataError(f"{frame.path}: no parameter file {frame.name}.npz or .pkl in {params_dir}")
    z = _read_params_file(path)
    missing = [k for k in ("global_orient", "body_pose", "transl", "betas") if k not in z]
    if missing:
        raise DataError(f"{path}: missing field(s) {', '.join(missing)}; expected global_orient, "
                        "body_pose, transl, betas")

    def arr(key, rows=None):
        try:
            a = np.asarray(z[key], dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as e:
            raise DataError(f"{path}: field {key!r} is not numeric ({e})") from e
        if rows is not None and a.size != rows * 3:
            raise DataError(f"{path}: field {key!r} has {a.size} values; expected {rows * 3} "
                            "(full axis-angle; PCA hand poses are not supported)")
        return a.reshape(-1, 3) if rows is not None else a

    J = len(model.parents)
    parts = [arr("global_orient", 1), arr("body_pose", 21 if model.kind != "smpl" else 23)]
    for key, rows in EXTRA_POSE_KEYS[model.kind]:
        parts.append(arr(key, rows) if key in z else np.zeros((rows, 3)))
    pose = np.concatenate(parts)
    transl, betas = arr("transl"), arr("betas")
    if pose.shape != (J, 3) or transl.shape != (3,):
        raise DataError(f"{path}: gives a ({pose.shape[0]}, 3) pose / {transl.shape} transl; the "
                        f"{model.kind} model needs ({J}, 3) / (3,)")
    if not (np.isfinite(pose).all() and np.isfinite(transl).all() and np.isfinite(betas).all()):
        raise DataError(f"{path}: pose, transl or betas contain NaN or Inf")
    return pose, transl, betas


def body_errors_mm(body: SkinnedBody, pose: np.ndarray, transl: np.ndarray,
                   verts: np.ndarray, batch: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame mean and max distance (mm) between the fite body posed by (pose, transl) and verts."""
    mean, mx = np.zeros(len(verts)), np.zeros(len(verts))
    for s in range(0, len(verts), batch):
        sl = slice(s, s + batch)
        x = body.posed_vertices(torch.from_numpy(pose[sl]), torch.from_numpy(transl[sl])).numpy()
        d = np.linalg.norm(x - verts[sl], axis=-1) * 1000.0
        mean[sl], mx[sl] = d.mean(1), d.max(1)
    return mean, mx


def import_resynth(
    src: str | os.PathLike,
    model_path: str | os.PathLike,
    out: str | os.PathLike,
    *,
    params_dir: str | os.PathLike | None = None,
    fit: FitSettings = DEFAULT_FIT,
    frames: slice | None = None,
    split: SplitSpec = SOURCE_SPLIT,
    settings: ImportSettings = DEFAULT_SETTINGS,
    progress: bool = False,
) -> ImportResult:
    """Import a folder of POP-packed ReSynth frames into ``out``.

    Args:
        src: folder of packed npz frames (or with train/, val/, test/ folders of them).
        model_path: the SMPL-X model file (.npz or .pkl) of the subject's gender.
        out: the subject folder to write.
        params_dir: released per-frame parameter files named by scan_name; None fits the poses.
        fit: fitting settings (when params_dir is None).
        frames: a slice of the sorted frames (None: all).
        split: the train/test split (default: the source's folders).
        settings: point count, seed, Poisson depth, resume/overwrite.
        progress: show progress bars.
    """
    model = read_smpl_model(model_path)
    found = list_resynth_frames(src)
    selected = found[frames] if frames is not None else found
    if not selected:
        raise DataError(f"{src}: --frames selects no frame of {len(found)}")
    V = model.v_template.shape[0]
    verts = np.stack([_body_verts(f.path, V) for f in selected])
    if params_dir is not None:
        rows = [read_params(Path(params_dir), f, model) for f in selected]
        pose, transl = np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])
        betas = rows[0][2][: model.num_betas]
        spread = max(float(np.abs(r[2][: model.num_betas] - betas).max()) for r in rows)
        if spread > 1e-6:
            log.warning("betas differ between parameter files (by up to %.3g); using %s's",
                        spread, selected[0].name)
        body = body_from_smpl(model, betas=betas)
        method = f"parameter files in {params_dir}"
    else:
        result = fit_poses(model, verts, fit, progress=progress)
        pose, transl = result.pose, result.transl
        body = body_from_smpl(model, betas=result.betas)
        method = f"fitted to body_verts ({fit.joints} joints, {fit.num_betas} betas)"
    mean_mm, max_mm = body_errors_mm(body, pose, transl, verts)
    worst = int(np.argmax(mean_mm))
    index = {f.name: i for i, f in enumerate(selected)}

    def make_frame(f: SourceFrame, rng) -> tuple[ScanFrame, dict]:
        z = read_npz_keys(f.path, ("scan_pc", "scan_n"))
        pc, n = np.asarray(z["scan_pc"], np.float64), np.asarray(z["scan_n"], np.float64)
        if pc.ndim != 2 or pc.shape[1] != 3 or n.shape != pc.shape:
            raise DataError(f"{f.path}: fields 'scan_pc' {pc.shape} / 'scan_n' {n.shape}; expected (N, 3) each")
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        if not (np.isfinite(pc).all() and np.isfinite(n).all()) or (norm < 1e-12).any():
            raise DataError(f"{f.path}: scan_pc/scan_n contain NaN, Inf or zero normals")
        n = n / norm
        v, fc = poisson_points(pc, n, depth=settings.poisson_depth, where=str(f.path))
        if len(pc) < settings.num_points:
            raise DataError(f"{f.path}: has {len(pc)} points; --num-points is {settings.num_points} "
                            "(lower it: every frame needs the same count)")
        keep = np.sort(rng.choice(len(pc), settings.num_points, replace=False))
        i = index[f.name]
        frame = ScanFrame(pose=pose[i], transl=transl[i], scan_v=v, scan_f=fc,
                          scan_pc=pc[keep].astype(np.float32), scan_n=n[keep].astype(np.float32))
        return frame, {"closed_by_poisson": True, "source_points": int(len(pc)),
                       "fit_mean_mm": float(mean_mm[i]), "fit_max_mm": float(max_mm[i])}

    fit_info = {"method": method, "mean_mm": float(mean_mm.mean()), "max_mm": float(max_mm.max()),
                "worst_frame": selected[worst].name, "betas": body.source_info.get("betas"),
                "settings": asdict(fit) if params_dir is None else None,
                "note": "fite bodies are pure LBS: SMPL-X pose blend shapes (and expressions) are "
                        "not modelled, so they are part of this error"}
    source = {"importer": "resynth", "folder": str(Path(src).resolve()), "model": str(model_path),
              "gender": model.gender, "params": None if params_dir is None else str(params_dir),
              "frames_found": len(found),
              "frame_selection": None if frames is None else [frames.start, frames.stop, frames.step]}
    return write_subject(out, body, selected, make_frame, split=split, settings=settings,
                         source=source, extra={"fit": fit_info, "gender": model.gender},
                         progress=progress)


def _body_verts(path: Path, V: int) -> np.ndarray:
    a = read_npz_keys(path, ("body_verts",))["body_verts"]
    if np.shape(a) != (V, 3) or not np.issubdtype(np.asarray(a).dtype, np.number):
        raise DataError(f"{path}: field 'body_verts' has shape {np.shape(a)}; expected ({V}, 3), the "
                        "vertex count of the model given with --smplx-model")
    return np.asarray(a, dtype=np.float64)
