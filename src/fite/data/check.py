"""Dataset validation (`fite check`): every problem of a subject folder, one line each, no traceback.

Checks the body, each split's frames against what the stages need (method §1.4: stage 1 needs closed
scan meshes, stage 2 training needs points + unit normals with one point count for every frame, test
frames need only pose and transl), shapes, dtypes, NaN/Inf, joint counts and corrupt files.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fite._util.io import load_npz
from fite.data.frame import POSE_FIELDS, SCAN_MESH_FIELDS, SCAN_POINT_FIELDS
from fite.data.layout import SPLITS
from fite.errors import FiteError
from fite.geometry.mesh import boundary_edge_count

NORMAL_TOL = 1e-3  # |‖n‖ − 1| above this is not a unit normal (float32 storage gives ~1e-7)
# What each split must hold for a given use; test frames carry the scan optionally (for evaluation).
REQUIRED = {
    "all": {"train": POSE_FIELDS + SCAN_MESH_FIELDS + SCAN_POINT_FIELDS, "test": POSE_FIELDS},
    "template": {"train": POSE_FIELDS + SCAN_MESH_FIELDS, "test": POSE_FIELDS},
    "avatar": {"train": POSE_FIELDS + SCAN_POINT_FIELDS, "test": POSE_FIELDS},
    "evaluate": {"train": POSE_FIELDS, "test": POSE_FIELDS + SCAN_MESH_FIELDS},
    "pose": {"train": POSE_FIELDS, "test": POSE_FIELDS},
}


@dataclass(frozen=True)
class Problem:
    """One thing wrong: where (file), which field ('' for the file itself), and what."""

    path: str
    field: str
    message: str

    def __str__(self) -> str:
        return (
            f"{self.path}: {'field ' + repr(self.field) + ' ' if self.field else ''}{self.message}"
        )


@dataclass
class CheckReport:
    """What `fite check` found: per-split frame counts, point counts, and every problem."""

    root: Path
    needs: str
    body_summary: str = ""
    frames: dict[str, int] = field(default_factory=dict)
    point_counts: dict[int, int] = field(default_factory=dict)  # Np -> number of frames
    closed_meshes: int = 0
    problems: list[Problem] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, path, fld: str, message: str) -> None:
        self.problems.append(Problem(str(path), fld, message))

    def summary_lines(self) -> list[str]:
        lines = [
            f"subject  {self.root}  (checked for: {self.needs})",
            f"body     {self.body_summary}",
        ]
        for split in SPLITS:
            if split in self.frames:
                lines.append(f"{split:<8} {self.frames[split]} frames")
        if self.point_counts:
            counts = ", ".join(
                f"{n} points x {k} frames" for n, k in sorted(self.point_counts.items())
            )
            lines.append(f"points   {counts}")
        lines.append(f"meshes   {self.closed_meshes} closed scan meshes")
        lines.append("status   OK" if self.ok else f"status   {len(self.problems)} problem(s):")
        return lines


def _check_array(report, path, key, a, *, cols: int, kind: str) -> bool:
    """Shape (N, cols), dtype kind and finiteness; returns whether the array is usable."""
    if a.ndim != 2 or a.shape[1] != cols:
        report.add(path, key, f"has shape {a.shape}; expected (N, {cols})")
        return False
    numeric = (
        np.issubdtype(a.dtype, np.floating)
        if kind == "float"
        else np.issubdtype(a.dtype, np.integer)
    )
    if not numeric:
        report.add(path, key, f"has dtype {a.dtype}; expected {kind}")
        return False
    if kind == "float" and not np.isfinite(a).all():
        report.add(path, key, f"contains NaN or Inf ({int((~np.isfinite(a)).any(1).sum())} rows)")
        return False
    return True


def _check_pose(report, path, z, num_joints: int | None) -> None:
    pose, transl = np.asarray(z["pose"]), np.asarray(z["transl"])
    if not (np.issubdtype(pose.dtype, np.number) and np.issubdtype(transl.dtype, np.number)):
        report.add(path, "pose", f"has dtype {pose.dtype}; expected float")
        return
    if pose.ndim == 1 and pose.size % 3 == 0:
        pose = pose.reshape(-1, 3)
    if pose.ndim != 2 or pose.shape[1] != 3:
        report.add(path, "pose", f"has shape {np.shape(z['pose'])}; expected (J, 3) or (J*3,)")
    elif num_joints is not None and pose.shape[0] != num_joints:
        report.add(
            path,
            "pose",
            f"has {pose.shape[0]} joints; expected {num_joints} (the body's joint count)",
        )
    elif not np.isfinite(pose).all():
        report.add(path, "pose", "contains NaN or Inf")
    if transl.shape != (3,):
        report.add(path, "transl", f"has shape {transl.shape}; expected (3,)")
    elif not np.isfinite(transl).all():
        report.add(path, "transl", "contains NaN or Inf")


def _check_mesh(report, path, z, *, closed_needed: bool) -> None:
    v, f = np.asarray(z["scan_v"]), np.asarray(z["scan_f"])
    if not (
        _check_array(report, path, "scan_v", v, cols=3, kind="float")
        and _check_array(report, path, "scan_f", f, cols=3, kind="int")
    ):
        return
    if len(f) == 0:
        report.add(path, "scan_f", "is empty; expected a closed triangle mesh")
        return
    if f.min() < 0 or f.max() >= len(v):
        report.add(path, "scan_f", f"indexes outside [0, {len(v)})")
        return
    boundary = boundary_edge_count(f)
    if boundary == 0:
        report.closed_meshes += 1
    elif closed_needed:
        report.add(
            path,
            "scan_f",
            f"is an open mesh ({boundary} boundary edges); stage 1 needs a closed scan "
            "(close it with Poisson: `fite import scans --close`)",
        )


def _check_points(report, path, z) -> None:
    pc, n = np.asarray(z["scan_pc"]), np.asarray(z["scan_n"])
    if not (
        _check_array(report, path, "scan_pc", pc, cols=3, kind="float")
        and _check_array(report, path, "scan_n", n, cols=3, kind="float")
    ):
        return
    if len(pc) != len(n):
        report.add(path, "scan_n", f"has {len(n)} rows; expected {len(pc)} (one per scan_pc point)")
        return
    bad = np.abs(np.linalg.norm(n.astype(np.float64), axis=1) - 1) > NORMAL_TOL
    if bad.any():
        report.add(
            path, "scan_n", f"has {int(bad.sum())} non-unit normals (|‖n‖−1| > {NORMAL_TOL})"
        )
    report.point_counts[len(pc)] = report.point_counts.get(len(pc), 0) + 1


def _check_frame(
    report, path: Path, split: str, needs: tuple[str, ...], num_joints: int | None
) -> None:
    try:
        z = load_npz(path)
    except FiteError as e:
        report.add(path, "", str(e).removeprefix(f"{path}: "))
        return
    missing = [k for k in needs if k not in z]
    if missing:
        report.add(
            path,
            "",
            f"missing field(s) {', '.join(missing)}; {split} frames need {', '.join(needs)}",
        )
    if all(k in z for k in POSE_FIELDS):
        _check_pose(report, path, z, num_joints)
    if all(k in z for k in SCAN_MESH_FIELDS):
        _check_mesh(report, path, z, closed_needed="scan_v" in needs)
    if all(k in z for k in SCAN_POINT_FIELDS):
        _check_points(report, path, z)


def check_subject(root: str | os.PathLike, *, needs: str = "all") -> CheckReport:
    """Validate ``data/<subject>``; never raises for problems in the data, it reports them.

    Args:
        root: the subject folder.
        needs: what the data must support: "all" (stages 1 and 2), "template", "avatar",
            "evaluate" or "pose".
    """
    from fite.body import SkinnedBody

    if needs not in REQUIRED:
        raise ValueError(f"needs must be one of {sorted(REQUIRED)}, got {needs!r}")
    root = Path(root)
    report = CheckReport(root=root, needs=needs)
    if not root.is_dir():
        report.add(root, "", "subject folder not found")
        return report
    num_joints = None
    body_path = root / "body.npz"
    try:
        body = SkinnedBody.load(body_path)
        num_joints = body.num_joints
        report.body_summary = (
            f"{body.num_vertices} vertices, {body.num_joints} joints, hash {body.hash}, "
            f"{body.source_info.get('model', '?')}"
        )
    except FiteError as e:
        report.body_summary = "unusable"
        report.add(body_path, "", str(e).removeprefix(f"{body_path}: "))
    for split in SPLITS:
        folder = root / split
        if split not in REQUIRED[needs] and not folder.is_dir():
            continue  # an optional split (extrapolation/)
        paths = sorted(folder.glob("*.npz")) if folder.is_dir() else []
        report.frames[split] = len(paths)
        if not paths and (split == "train" or (needs == "evaluate" and split == "test")):
            report.add(folder, "", f"no frames; the {split} split needs at least one <frame>.npz")
        fields = REQUIRED[needs].get(split, REQUIRED[needs]["test"])  # extrapolation: a test split
        for path in paths:
            _check_frame(report, path, split, fields, num_joints)
    if len(report.point_counts) > 1:
        counts = ", ".join(f"{n} ({k} frames)" for n, k in sorted(report.point_counts.items()))
        report.add(
            root,
            "scan_pc",
            f"point counts differ across frames: {counts}; stage 2 batches all points "
            "of every frame, so resample them: `fite check "
            f"{root} --resample-points {max(report.point_counts)}`",
        )
    return report
