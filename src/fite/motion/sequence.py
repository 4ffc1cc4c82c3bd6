"""MotionSequence: a pose sequence made for one body, and its npz file (poses, transl, fps, names, body hash)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from fite._util.checks import check_finite, check_shape
from fite._util.io import load_npz, save_npz
from fite._util.tensors import dataclass_to
from fite.errors import DataError, FiteError, ShapeError

FIELDS = ("poses", "transl", "fps", "joint_names", "body_hash", "name")  # "name" is optional


@dataclass(frozen=True)
class MotionSequence:
    """Poses of one body over time.

    Attributes:
        poses: (T, J, 3) float64 axis-angle local rotations relative to the body's rest pose.
        transl: (T, 3) float64 root translation, metres (posed root joint = rest root joint + transl).
        fps: frames per second.
        joint_names: the body's J joint names.
        body_hash: ``SkinnedBody.hash`` of the body the poses were made for.
        name: a short label (source file or procedural motion name).
    """

    poses: Tensor
    transl: Tensor
    fps: float
    joint_names: tuple[str, ...]
    body_hash: str
    name: str = ""

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])

    def to(self, device=None, dtype=None) -> MotionSequence:
        return dataclass_to(self, device, dtype)

    def validate(self, *, where: str = "motion") -> MotionSequence:
        dims = check_shape("poses", self.poses, "T J 3", where=where, kind="float")
        check_shape("transl", self.transl, "T 3", dims=dims, where=where, kind="float")
        if dims["T"] < 1 or dims["J"] < 1:
            raise ShapeError(
                f"{where}: field 'poses' has shape {tuple(self.poses.shape)}; expected "
                "(T, J, 3) with at least one frame and one joint"
            )
        check_finite("poses", self.poses, where=where)
        check_finite("transl", self.transl, where=where)
        if len(self.joint_names) != dims["J"]:
            raise DataError(
                f"{where}: field 'joint_names' has {len(self.joint_names)} names; expected J={dims['J']}"
            )
        if not (self.fps > 0 and np.isfinite(self.fps)):
            raise DataError(f"{where}: field 'fps' is {self.fps}; expected a positive number")
        return self

    def check_body(self, body, *, where: str = "motion") -> None:
        """Refuse a sequence made for another body (hash or joint names differ)."""
        if self.body_hash != body.hash or tuple(self.joint_names) != tuple(body.joint_names):
            raise DataError(
                f"{where}: made for body {self.body_hash} ({len(self.joint_names)} joints), not for this "
                f"body {body.hash} ({body.num_joints} joints); re-run `fite motion` with --body"
            )

    def slice(self, frames: slice) -> MotionSequence:
        return MotionSequence(
            self.poses[frames],
            self.transl[frames],
            self.fps,
            self.joint_names,
            self.body_hash,
            self.name,
        )

    def save(self, path: str | os.PathLike) -> None:
        save_npz(
            path,
            {
                "poses": self.poses.detach().cpu().numpy().astype(np.float64),
                "transl": self.transl.detach().cpu().numpy().astype(np.float64),
                "fps": np.float64(self.fps),
                "joint_names": np.array(self.joint_names, dtype=np.str_),
                "body_hash": np.array(self.body_hash, dtype=np.str_),
                "name": np.array(self.name, dtype=np.str_),
            },
        )

    @classmethod
    def load(cls, path: str | os.PathLike, *, body=None) -> MotionSequence:
        """Read a sequence npz; with ``body`` given, refuse one made for another body.

        Raises:
            DataError: the file is missing, not an npz, or a field is absent, of the wrong kind or
                shape, or not finite; the message names the file and the field.
        """
        path = Path(path)
        z = load_npz(path, FIELDS)  # only these members are read; sizes bounded by the file
        missing = [k for k in FIELDS[:-1] if k not in z]
        if missing:
            raise DataError(
                f"{path}: missing field(s) {', '.join(missing)}; not a fite motion file"
            )
        for key, kinds, what in (
            ("poses", "iuf", "real numbers"),
            ("transl", "iuf", "real numbers"),
            ("fps", "iuf", "a real number"),
            ("joint_names", "U", "strings"),
            ("body_hash", "U", "a string"),
            ("name", "U", "a string"),
        ):
            if key in z and z[key].dtype.kind not in kinds:
                raise DataError(f"{path}: field {key!r} has dtype {z[key].dtype}; expected {what}")
        for key in ("fps", "body_hash", "name"):
            if key in z and z[key].ndim != 0:
                raise DataError(
                    f"{path}: field {key!r} has shape {z[key].shape}; expected a scalar ()"
                )
        if z["joint_names"].ndim != 1:
            raise DataError(
                f"{path}: field 'joint_names' has shape {z['joint_names'].shape}; expected (J,)"
            )
        seq = cls(
            poses=torch.from_numpy(np.asarray(z["poses"], dtype=np.float64)),
            transl=torch.from_numpy(np.asarray(z["transl"], dtype=np.float64)),
            fps=float(z["fps"]),
            joint_names=tuple(str(s) for s in z["joint_names"]),
            body_hash=str(z["body_hash"]),
            name=str(z["name"]) if "name" in z else path.stem,
        )
        try:
            seq.validate(where=str(path))
        except FiteError as e:
            raise DataError(str(e)) from e
        if body is not None:
            seq.check_body(body, where=str(path))
        return seq
