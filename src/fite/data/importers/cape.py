"""Import the raw CAPE release (method §7.1): clothed SMPL-topology registrations with their poses.

Layout read::

    CAPE_ROOT/sequences/<subject>/<outfit>_<motion>/*.npz     v_posed (V, 3) world space (transl
                                                               included), pose (72,), transl (3,)
    CAPE_ROOT/minimal_body_shape/<subject>/<subject>_minimal.npy   (V, 3) minimal T-pose body

V is the SMPL model's vertex count (6890 for the released SMPL). The body is the user's SMPL model
with the minimal mesh as its template (betas zero, method §1.1); each frame's scan mesh is
(v_posed, SMPL faces), which is closed. SMPL's pose convention and rest pose (T-pose) are fite's, so
``pose`` maps directly.
"""

from __future__ import annotations

import fnmatch
import os
from pathlib import Path

import numpy as np

from fite._util.io import load_npz
from fite.body import body_from_smpl, read_smpl_model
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
from fite.errors import BodyModelError, DataError

GENDERS = ("female", "male", "neutral")


def list_cape_frames(
    root: str | os.PathLike, subject: str, outfit: str, *, motions: str | None = None
) -> tuple[list[SourceFrame], list[str]]:
    """Frames of ``<outfit>_<motion>`` sequences of a subject, sorted by sequence then file.

    Args:
        root: CAPE_ROOT.
        subject: e.g. "00096".
        outfit: e.g. "longshort"; sequences are the folders named ``<outfit>_*``.
        motions: comma-separated glob patterns on the motion part (e.g. "ATUsquat,hips*").

    Returns:
        The frames (named by file stem, prefixed with the sequence when the stem does not start
        with it) and the sequence names used.
    """
    seq_root = Path(root) / "sequences" / subject
    if not seq_root.is_dir():
        raise DataError(f"{seq_root}: not found; expected CAPE_ROOT/sequences/<subject>/")
    prefix = f"{outfit}_"
    all_seqs = sorted(p for p in seq_root.iterdir() if p.is_dir())
    seqs = [p for p in all_seqs if p.name.startswith(prefix)]
    if not seqs:
        outfits = sorted({p.name.split("_", 1)[0] for p in all_seqs})
        raise DataError(
            f"{seq_root}: no sequence folder named {prefix}<motion>; outfits found: "
            f"{', '.join(outfits) or 'none'}"
        )
    if motions:
        pats = [m.strip() for m in motions.split(",") if m.strip()]
        seqs = [p for p in seqs if any(fnmatch.fnmatchcase(p.name[len(prefix):], m) for m in pats)]
        if not seqs:
            raise DataError(f"{seq_root}: no {outfit} sequence matches --motions {motions!r}")
    frames = []
    for seq in seqs:
        files = sorted(seq.glob("*.npz"))
        if not files:
            raise DataError(f"{seq}: sequence folder holds no .npz frames")
        for path in files:
            name = path.stem if path.stem.startswith(seq.name) else f"{seq.name}.{path.stem}"
            frames.append(SourceFrame(name=name, path=path))
    return frames, [s.name for s in seqs]


def read_minimal_body(root: str | os.PathLike, subject: str) -> tuple[np.ndarray, Path]:
    """(V, 3) float64 minimal T-pose vertices of a CAPE subject and the file they came from."""
    path = Path(root) / "minimal_body_shape" / subject / f"{subject}_minimal.npy"
    if not path.is_file():
        raise DataError(f"{path}: not found; CAPE's minimal body shape of subject {subject} is needed")
    try:
        v = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as e:
        raise DataError(f"{path}: not a readable .npy array ({e})") from e
    v = np.asarray(v, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise DataError(f"{path}: has shape {v.shape}; expected (V, 3) minimal-body vertices")
    return v, path


def resolve_gender(model_gender: str | None, gender: str | None, model_path: str) -> str | None:
    """``--gender`` when given (it must agree with a gender the model file name states), else the file's."""
    if gender is None:
        return model_gender
    if gender not in GENDERS:
        raise BodyModelError(f"--gender {gender!r}: expected one of {', '.join(GENDERS)}")
    if model_gender is not None and model_gender != gender:
        raise BodyModelError(
            f"{model_path}: the model file is for gender {model_gender!r} but --gender is "
            f"{gender!r}; pass the {gender} SMPL model"
        )
    return gender


def read_cape_frame(path: Path, num_vertices: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """v_posed (V, 3), pose (24, 3) and transl (3,) of one CAPE frame npz."""
    z = load_npz(path)
    missing = [k for k in ("v_posed", "pose", "transl") if k not in z]
    if missing:
        raise DataError(f"{path}: missing field(s) {', '.join(missing)}; a CAPE frame has v_posed, pose, transl")
    v = np.asarray(z["v_posed"], dtype=np.float64)
    pose = np.asarray(z["pose"], dtype=np.float64).reshape(-1)
    transl = np.asarray(z["transl"], dtype=np.float64).reshape(-1)
    if v.shape != (num_vertices, 3):
        raise DataError(
            f"{path}: field 'v_posed' has shape {v.shape}; expected ({num_vertices}, 3), the SMPL "
            "model's vertex count"
        )
    if pose.size % 3 or transl.shape != (3,):
        raise DataError(f"{path}: fields 'pose' {pose.shape} / 'transl' {transl.shape}; expected (72,) / (3,)")
    if not (np.isfinite(v).all() and np.isfinite(pose).all() and np.isfinite(transl).all()):
        raise DataError(f"{path}: v_posed, pose or transl contains NaN or Inf")
    return v, pose.reshape(-1, 3), transl


def import_cape(
    root: str | os.PathLike,
    subject: str,
    outfit: str,
    model_path: str | os.PathLike,
    out: str | os.PathLike,
    *,
    motions: str | None = None,
    gender: str | None = None,
    frames: slice | None = None,
    split: SplitSpec = DEFAULT_SPLIT,
    settings: ImportSettings = DEFAULT_SETTINGS,
    progress: bool = False,
) -> ImportResult:
    """Import one CAPE subject + outfit into ``out``.

    Args:
        root: CAPE_ROOT (holding ``sequences/`` and ``minimal_body_shape/``).
        subject: CAPE subject id, e.g. "00096".
        outfit: outfit name, e.g. "longshort".
        model_path: the SMPL model file (.pkl or .npz) of the subject's gender.
        out: the subject folder to write.
        motions: comma-separated globs on the motion names (None: all of the outfit's sequences).
        gender: the subject's gender (checked against the model file's name when it states one).
        frames: a slice of the sorted frames (None: all).
        split: the train/test split.
        settings: point count, seed, resume/overwrite (``close`` only matters for a non-closed model).
        progress: show a progress bar.
    """
    model = read_smpl_model(model_path)
    if model.kind != "smpl":
        raise BodyModelError(f"{model_path}: is an {model.kind} model; CAPE needs the 24-joint SMPL model")
    gender = resolve_gender(model.gender, gender, str(model_path))
    minimal, minimal_path = read_minimal_body(root, subject)
    body = body_from_smpl(model, tpose_vertices=minimal)
    found, seqs = list_cape_frames(root, subject, outfit, motions=motions)
    selected = found[frames] if frames is not None else found
    faces = model.faces

    def make_frame(f: SourceFrame, rng) -> tuple[ScanFrame, dict]:
        v, pose, transl = read_cape_frame(f.path, body.num_vertices)
        v, fc, closed = closed_mesh(v, faces, settings=settings, where=str(f.path), rng=rng)
        return ScanFrame(pose=pose, transl=transl, scan_v=v, scan_f=fc, name=f.name), {
            "closed_by_poisson": closed}

    source = {
        "importer": "cape", "root": str(Path(root).resolve()), "subject": subject, "outfit": outfit,
        "motions": motions, "sequences": seqs, "model": str(model_path), "gender": gender,
        "minimal_body": str(minimal_path), "frames_found": len(found),
        "frame_selection": None if frames is None else [frames.start, frames.stop, frames.step],
    }
    return write_subject(out, body, selected, make_frame, split=split, settings=settings,
                         source=source, extra={"gender": gender}, progress=progress)
