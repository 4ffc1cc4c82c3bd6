"""SkinnedBody: a rigged minimal body (rest mesh, dense weights, skeleton, T-pose), its file format and checks.

Canonical frame: Y up, +Z the body's front, +X the body's left, metres. Pose 0
always means the body's rest pose; ``tpose`` holds the rotations from the rest pose to a T-pose, and
``canonical_pose`` spreads the hips of that T-pose (method §1.2).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from fite._util.checks import check_finite, check_shape
from fite._util.io import load_npz, save_npz
from fite._util.tensors import dataclass_to
from fite.body.kinematics import Kinematics, forward_kinematics, skin_points
from fite.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from fite.errors import BodyModelError, FiteError

FORMAT_VERSION = 1
WEIGHT_SUM_TOL = 1e-5  # rows of stored weights sum to 1 within float32 round-off
SMPL_JOINT_NAMES = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hand",
    "right_hand",
)
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)
FRONT_AXIS = (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class SkinnedBody:
    """A rigged minimal body in the canonical frame.

    Attributes:
        vertices: (V, 3) float64 rest-pose vertices, metres.
        faces: (F, 3) int64 triangle indices, counter-clockwise seen from outside.
        weights: (V, J) float64 dense skinning weights, rows summing to 1.
        joints: (J, 3) float64 rest joint positions.
        parents: (J,) int64 parent per joint, −1 for the root; parents precede children.
        joint_names: J names (SMPL names where the skeleton maps onto SMPL's).
        tpose: (J, 3) float64 axis-angle pose, relative to the rest pose, that gives a T-pose.
        source: JSON text describing where the body came from (model, phenotype, file).
    """

    vertices: Tensor
    faces: Tensor
    weights: Tensor
    joints: Tensor
    parents: Tensor
    joint_names: tuple[str, ...]
    tpose: Tensor
    source: str = "{}"
    _hash: list = field(default_factory=list, repr=False, compare=False)

    # ----------------------------------------------------------------- basic properties
    @property
    def num_joints(self) -> int:
        return int(self.joints.shape[0])

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def source_info(self) -> dict:
        return json.loads(self.source)

    @property
    def hash(self) -> str:
        """Content hash (16 hex digits) of geometry, weights, skeleton and T-pose."""
        if not self._hash:
            h = hashlib.sha256()
            for t in (self.vertices, self.weights, self.joints, self.tpose):
                h.update(
                    np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float64)
                    .round(9)
                    .tobytes()
                )
            for t in (self.faces, self.parents):
                h.update(np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.int64).tobytes())
            h.update("\n".join(self.joint_names).encode())
            self._hash.append(h.hexdigest()[:16])
        return self._hash[0]

    def joint_index(self, name: str) -> int:
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise BodyModelError(
                f"body has no joint named {name!r}; joints are {', '.join(self.joint_names)}"
            ) from None

    def to(self, device=None, dtype=None) -> SkinnedBody:
        return dataclass_to(self, device, dtype)

    # ----------------------------------------------------------------- poses
    def zero_pose(self) -> Tensor:
        """(J, 3) zeros: the rest pose."""
        return torch.zeros_like(self.joints)

    def canonical_pose(self, leg_angle_deg: float = 15.0) -> Tensor:
        """The T-pose with the left hip turned by +leg_angle and the right by −leg_angle about +Z.

        The extra rotation is applied on top of the T-pose hip rotations (method §1.2).
        """
        pose = self.tpose.clone()
        z = torch.tensor(FRONT_AXIS, dtype=pose.dtype, device=pose.device)
        for name, sign in (("left_hip", 1.0), ("right_hip", -1.0)):
            j = self.joint_index(name)
            Rz = axis_angle_to_matrix(z * math.radians(sign * leg_angle_deg))
            pose[j] = matrix_to_axis_angle(Rz @ axis_angle_to_matrix(pose[j]))
        return pose

    def kinematics(self, pose: Tensor, transl: Tensor | None = None) -> Kinematics:
        """FK for (B, J, 3) or (J, 3) poses; a single pose gets a batch dim of 1."""
        pose = pose.to(self.joints.dtype)
        if pose.ndim == 2:
            pose = pose[None]
            transl = None if transl is None else transl.reshape(1, 3)
        return forward_kinematics(pose, self.joints, self.parents, transl)

    def posed_vertices(self, pose: Tensor, transl: Tensor | None = None) -> Tensor:
        """LBS of the rest mesh: (B, J, 3) → (B, V, 3) (or (J, 3) → (V, 3))."""
        single = pose.ndim == 2
        kin = self.kinematics(pose, transl)
        v = skin_points(self.vertices.to(kin.A.dtype), self.weights.to(kin.A.dtype), kin.A)
        return v[0] if single else v

    # ----------------------------------------------------------------- checks and files
    def validate(self, *, where: str = "body") -> SkinnedBody:
        """Check shapes, dtypes, finiteness, weight rows, tree order and names; return self."""
        dims = check_shape("vertices", self.vertices, "V 3", where=where, kind="float")
        check_shape("faces", self.faces, "F 3", dims=dims, where=where, kind="int")
        check_shape("weights", self.weights, "V J", dims=dims, where=where, kind="float")
        check_shape("joints", self.joints, "J 3", dims=dims, where=where, kind="float")
        check_shape("parents", self.parents, "J", dims=dims, where=where, kind="int")
        check_shape("tpose", self.tpose, "J 3", dims=dims, where=where, kind="float")
        for name in ("vertices", "weights", "joints", "tpose"):
            check_finite(name, getattr(self, name), where=where)
        V, J = dims["V"], dims["J"]
        if V == 0 or J == 0:
            raise BodyModelError(
                f"{where}: the body has {V} vertices and {J} joints; expected at least one of each"
            )
        if len(self.joint_names) != J:
            raise BodyModelError(
                f"{where}: field 'joint_names' has {len(self.joint_names)} names; expected J={J}"
            )
        if len(set(self.joint_names)) != J:
            raise BodyModelError(f"{where}: field 'joint_names' has duplicates")
        if self.faces.numel() and (int(self.faces.min()) < 0 or int(self.faces.max()) >= V):
            raise BodyModelError(f"{where}: field 'faces' indexes outside [0, {V})")
        par = self.parents.tolist()
        if (
            par[0] != -1
            or any(p < 0 for p in par[1:])
            or any(p >= j for j, p in enumerate(par) if j)
        ):
            raise BodyModelError(
                f"{where}: field 'parents' must be −1 for joint 0 only and precede each child; got {par}"
            )
        if float(self.weights.min()) < -1e-9:
            raise BodyModelError(
                f"{where}: field 'weights' has negative entries (min {float(self.weights.min()):.3g})"
            )
        err = float((self.weights.sum(1) - 1).abs().max())
        if err > WEIGHT_SUM_TOL:
            raise BodyModelError(
                f"{where}: field 'weights' rows must sum to 1; worst row is off by {err:.3g}"
            )
        return self

    def save(self, path: str | os.PathLike) -> None:
        """Write ``body.npz`` atomically (no pickled objects)."""
        save_npz(
            path,
            {
                "format_version": np.int64(FORMAT_VERSION),
                "vertices": self.vertices.detach().cpu().numpy().astype(np.float64),
                "faces": self.faces.detach().cpu().numpy().astype(np.int64),
                "weights": self.weights.detach().cpu().numpy().astype(np.float64),
                "joints": self.joints.detach().cpu().numpy().astype(np.float64),
                "parents": self.parents.detach().cpu().numpy().astype(np.int64),
                "joint_names": np.array(self.joint_names, dtype=np.str_),
                "tpose": self.tpose.detach().cpu().numpy().astype(np.float64),
                "source": np.array(self.source, dtype=np.str_),
                "body_hash": np.array(self.hash, dtype=np.str_),
            },
        )

    @classmethod
    def load(cls, path: str | os.PathLike) -> SkinnedBody:
        """Read and validate a ``body.npz``; every problem is a FiteError naming the file and field.

        Raises:
            DataError: a missing or unreadable file (see :func:`fite._util.io.load_npz`).
            BodyModelError: a missing field, a wrong dtype or shape, NaN, bad weights or tree, an
                altered file, or a newer format.
        """
        path = Path(path)
        z = load_npz(path)
        required = ("vertices", "faces", "weights", "joints", "parents", "joint_names", "tpose")
        missing = [k for k in required if k not in z]
        if missing:
            raise BodyModelError(
                f"{path}: missing field(s) {', '.join(missing)}; a body.npz needs {', '.join(required)}"
            )
        version = int(_field(path, z, "format_version", "iu", ())) if "format_version" in z else 1
        if version > FORMAT_VERSION:
            raise BodyModelError(
                f"{path}: format_version {version} is newer than this fite ({FORMAT_VERSION})"
            )
        names = _field(path, z, "joint_names", "U", None)
        if names.ndim != 1:
            raise BodyModelError(
                f"{path}: field 'joint_names' has shape {names.shape}; expected (J,) strings"
            )
        source = str(_field(path, z, "source", "U", ())) if "source" in z else "{}"
        try:
            if not isinstance(json.loads(source), dict):
                raise ValueError("not a JSON object")
        except ValueError as e:
            raise BodyModelError(f"{path}: field 'source' is not a JSON object ({e})") from e
        floats = {k: torch.from_numpy(_field(path, z, k, "biuf", None).astype(np.float64))
                  for k in ("vertices", "weights", "joints", "tpose")}
        ints = {k: torch.from_numpy(_field(path, z, k, "iu", None).astype(np.int64))
                for k in ("faces", "parents")}
        body = cls(**floats, **ints, joint_names=tuple(names.tolist()), source=source)
        try:
            body.validate(where=str(path))
        except FiteError as e:
            raise BodyModelError(str(e)) from e
        stored = str(_field(path, z, "body_hash", "U", ())) if "body_hash" in z else body.hash
        if stored != body.hash:
            raise BodyModelError(
                f"{path}: field 'body_hash' is {stored} but the content hashes to {body.hash}; "
                "the file was altered"
            )
        return body


_KIND_NAMES = {"biuf": "numbers", "iu": "integers", "U": "text"}


def _field(path: Path, z: dict, key: str, kinds: str, shape: tuple | None) -> np.ndarray:
    """``z[key]`` when its dtype kind is one of ``kinds`` (and its shape is ``shape`` if given).

    Checked before any cast: strings would parse as numbers, complex values lose their imaginary
    part and float faces would be truncated.
    """
    a = z[key]
    if a.dtype.kind not in kinds:
        raise BodyModelError(
            f"{path}: field {key!r} has dtype {a.dtype}; expected {_KIND_NAMES[kinds]}"
        )
    if shape is not None and a.shape != shape:
        raise BodyModelError(f"{path}: field {key!r} has shape {a.shape}; expected {shape}")
    return a
