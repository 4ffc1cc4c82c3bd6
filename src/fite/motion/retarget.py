"""Retargeting BVH motion onto a SkinnedBody by SMPL joint names, and resampling pose sequences.

The BVH skeleton and the body rest in different poses (CMU files: a T-pose or arms down, thighs
splayed ~20°; Anny: an A-pose), so each mapped bone's rest direction is aligned and WORLD rotations
are transferred, twist included: for body joint j driven by BVH joint b, with C_j the rest alignment
(C_j · d_body = d_bvh), the body's world rotation is W_j(t) = W_b(t) · C_j and its local rotation
W_parent(j)(t)ᵀ · W_j(t). Posed body bone directions then equal the BVH's. The BVH frame of the CMU
files already matches fite's canonical axes (Y up, +Z front, +X left), so no axis change is made.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from fite.body.kinematics import forward_kinematics
from fite.body.skinned_body import SkinnedBody
from fite.errors import BodyModelError, DataError, NonFiniteError
from fite.motion.bvh import BvhMotion
from fite.motion.sequence import MotionSequence
from fite.motion.units import CMU_UNIT

log = logging.getLogger(__name__)

ZERO_BONE = 1e-6  # file units: a bone shorter than this has no direction (zero OFFSETs in CMU files)
ZERO_BODY_BONE = 1e-9  # metres: the same for the body's rest joints
FOOT_JOINTS = ("left_ankle", "right_ankle", "left_foot", "right_foot")
FLOOR_PERCENTILE = 5.0  # foot contact height: robust to jumps and to a few bad frames
RESAMPLE_SNAP = 1e-9  # source frame positions this close to an integer are taken as that frame
MAX_UPSAMPLE = 100  # resampling makes at most this many frames per source frame: beyond, an fps is a typo
ZERO_DIR = 1e-9  # a frame's second direction this close to parallel to the first gives no frame
# Limb joints: a BVH lacking any of them would leave a limb segment frozen while the body moves.
CORE_JOINTS = tuple(f"{s}_{j}" for s in ("left", "right")
                    for j in ("hip", "knee", "ankle", "shoulder", "elbow", "wrist"))

# SMPL joint name -> (BVH joint giving the position, BVH joint whose world rotation drives it).
# The two differ where two BVH neck joints collapse into one target neck (the upper one's world
# rotation already holds both).
_MB = {
    "pelvis": "Hips", "left_hip": "LeftUpLeg", "right_hip": "RightUpLeg", "spine1": "LowerBack",
    "left_knee": "LeftLeg", "right_knee": "RightLeg", "spine2": "Spine", "left_ankle": "LeftFoot",
    "right_ankle": "RightFoot", "spine3": "Spine1", "left_foot": "LeftToeBase",
    "right_foot": "RightToeBase", "neck": ("Neck", "Neck1"), "left_collar": "LeftShoulder",
    "right_collar": "RightShoulder", "head": "Head", "left_shoulder": "LeftArm",
    "right_shoulder": "RightArm", "left_elbow": "LeftForeArm", "right_elbow": "RightForeArm",
    "left_wrist": "LeftHand", "right_wrist": "RightHand", "left_hand": "LeftFingerBase",
    "right_hand": "RightFingerBase",
}
_MAX = {
    "pelvis": "Hips", "left_hip": "LeftHip", "right_hip": "RightHip", "spine1": "lowerback",
    "left_knee": "LeftKnee", "right_knee": "RightKnee", "spine2": "Chest", "left_ankle": "LeftAnkle",
    "right_ankle": "RightAnkle", "spine3": "Chest2", "left_foot": "LeftToe", "right_foot": "RightToe",
    "neck": ("lowerneck", "Neck"), "left_collar": "LeftCollar", "right_collar": "RightCollar",
    "head": "Head", "left_shoulder": "LeftShoulder", "right_shoulder": "RightShoulder",
    "left_elbow": "LeftElbow", "right_elbow": "RightElbow", "left_wrist": "LeftWrist",
    "right_wrist": "RightWrist", "left_hand": "lhand", "right_hand": "rhand",
}
BVH_VARIANTS: dict[str, dict[str, tuple[str, str]]] = {
    name: {k: (v, v) if isinstance(v, str) else v for k, v in table.items()}
    for name, table in (("motionbuilder", _MB), ("3dsmax", _MAX))
}
# Joints with several children get a full rest frame from two directions (primary, secondary); a
# direction is a child name (from the joint to it) or a pair (a, b) meaning b − a.
_FRAME_JOINTS = {
    "pelvis": (("right_hip", "left_hip"), "spine1"),  # hip line exact, then the spine's lean
    "spine3": ("neck", ("right_shoulder", "left_shoulder")),  # spine direction, then shoulder line
}
_LEG_SEGMENTS = [(f"{s}_hip", f"{s}_knee") for s in ("left", "right")] + [
    (f"{s}_knee", f"{s}_ankle") for s in ("left", "right")]


@dataclass(frozen=True, eq=False)
class RetargetMap:
    """How a BVH skeleton drives a body.

    Attributes:
        variant: the name table used (a key of ``BVH_VARIANTS``).
        bvh_pos: (J,) int64 BVH joint giving each body joint's position, −1 where unmapped.
        bvh_rot: (J,) int64 BVH joint whose world rotation drives each body joint, −1 where unmapped.
        align: (J, 3, 3) float64 rest alignments C_j (identity where unmapped).
        scale: metres per BVH file unit for the root trajectory: the body/BVH leg-length ratio
            (hip→knee→ankle), or ``unit`` when not scaling to the body.
    """

    variant: str
    bvh_pos: np.ndarray
    bvh_rot: np.ndarray
    align: np.ndarray
    scale: float

    @property
    def mapped(self) -> np.ndarray:
        """(J,) bool: body joints driven by the BVH."""
        return self.bvh_rot >= 0


def detect_variant(bvh: BvhMotion) -> str:
    """The name table of ``BVH_VARIANTS`` that matches most BVH joint names (the leg names differ)."""
    names = set(bvh.names)
    score = {v: sum(p in names and r in names for p, r in t.values()) for v, t in BVH_VARIANTS.items()}
    best = max(score, key=score.get)
    if score[best] < 8:
        raise DataError(
            f"{bvh.path or 'bvh'}: joint names match no known BVH naming ({', '.join(BVH_VARIANTS)}); "
            f"found {', '.join(bvh.names[:8])}, ..."
        )
    return best


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _frame(primary: np.ndarray, secondary: np.ndarray, zero: float) -> np.ndarray | None:
    """(3, 3) orthonormal frame with columns e1 ∥ primary, e2 in the primary–secondary plane.

    None where the directions span no plane: a bone shorter than ``zero``, or parallel bones.
    """
    if np.linalg.norm(primary) < zero or np.linalg.norm(secondary) < zero:
        return None
    e1 = _unit(primary)
    perp = secondary - (secondary @ e1) * e1
    if np.linalg.norm(perp) < ZERO_DIR * np.linalg.norm(secondary):
        return None
    e2 = _unit(perp)
    return np.stack([e1, e2, np.cross(e1, e2)], axis=1)


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking direction a to b (a π turn about a perpendicular if opposite)."""
    a, b = _unit(a), _unit(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        axis = np.cross(a, np.eye(3)[np.argmin(np.abs(a))])
        s = 0.0
    return Rotation.from_rotvec(_unit(axis) * np.arctan2(s, c)).as_matrix()


class _Rest:
    """Rest-pose geometry of both skeletons, with zero-length bones skipped."""

    def __init__(self, bvh: BvhMotion, body: SkinnedBody, table: dict[str, tuple[str, str]]):
        self.bvh, self.table = bvh, table
        self.bvh_x = bvh.rest_positions()
        self.body_x = body.joints.detach().cpu().numpy().astype(np.float64)
        self.names = body.joint_names
        self.parents = body.parents.tolist()
        self.pos = {n: bvh.names.index(p) for n, (p, r) in table.items()
                    if n in self.names and p in bvh.names and r in bvh.names}
        # First (lowest-index) child of each BVH joint, −1 for none: chains are walked in O(length).
        J = bvh.num_joints
        first = np.full(J, J)
        kids = np.flatnonzero(bvh.parents >= 0)
        np.minimum.at(first, bvh.parents[kids], kids)
        self.first_child = np.where(first < J, first, -1)

    def bvh_dir(self, name: str, target: str | tuple[str, str]) -> np.ndarray:
        a, b = (name, target) if isinstance(target, str) else target
        i, k = self.pos[a], self.pos[b]
        d = self.bvh_x[k] - self.bvh_x[i]
        while np.linalg.norm(d) < ZERO_BONE:  # e.g. Spine1 -> Neck: follow the first child chain
            if self.first_child[k] >= 0:
                k = int(self.first_child[k])
                d = self.bvh_x[k] - self.bvh_x[i]
                continue
            ends = np.flatnonzero(self.bvh.end_site_parents == k)
            if len(ends) == 0:
                return d
            return d + self.bvh.end_site_offsets[ends[0]]
        return d

    def body_dir(self, name: str, target: str | tuple[str, str]) -> np.ndarray:
        a, b = (name, target) if isinstance(target, str) else target
        return self.body_x[self.names.index(b)] - self.body_x[self.names.index(a)]

    def first_mapped_descendant(self, j: int) -> str | None:
        anc = {j}
        for k in range(j + 1, len(self.parents)):
            if self.parents[k] in anc:
                if self.names[k] in self.pos:
                    return self.names[k]
                anc.add(k)
        return None


def _alignment(rest: _Rest, j: int, align: np.ndarray) -> np.ndarray:
    name = rest.names[j]
    frame = _FRAME_JOINTS.get(name)
    if frame and all(n in rest.pos for d in frame for n in ((d,) if isinstance(d, str) else d)):
        F_bvh = _frame(rest.bvh_dir(name, frame[0]), rest.bvh_dir(name, frame[1]), ZERO_BONE)
        F_body = _frame(rest.body_dir(name, frame[0]), rest.body_dir(name, frame[1]), ZERO_BODY_BONE)
        if F_bvh is not None and F_body is not None:  # else: degenerate rest bones, as for one child
            return F_bvh @ F_body.T
    child = rest.first_mapped_descendant(j)
    if child is not None:
        d_bvh, d_body = rest.bvh_dir(name, child), rest.body_dir(name, child)
        if np.linalg.norm(d_bvh) > ZERO_BONE and np.linalg.norm(d_body) > ZERO_BODY_BONE:
            return _rotation_between(d_body, d_bvh)
    # A leaf (head, toes, hands): keep the nearest mapped ancestor's alignment.
    p = rest.parents[j]
    while p >= 0 and rest.names[p] not in rest.pos:
        p = rest.parents[p]
    return align[p] if p >= 0 else np.eye(3)


def _check_sources(bvh: BvhMotion, body: SkinnedBody, rest: _Rest, variant: str) -> None:
    """Refuse a BVH lacking a limb joint the body has; warn about other body joints left unmapped."""
    table = BVH_VARIANTS[variant]
    lost = [n for n in body.joint_names if n in table and n not in rest.pos]
    core = [n for n in lost if n in CORE_JOINTS]
    if core:
        raise DataError(
            f"{bvh.path or 'bvh'}: no BVH joint for body joint(s) "
            + ", ".join(f"{n} ({'/'.join(dict.fromkeys(table[n]))})" for n in core)
            + f" in {variant} naming; expected every limb joint, or the limb would stay frozen"
        )
    if lost:
        log.warning("%s: body joint(s) %s get no BVH joint (%s naming) and keep their rest pose",
                    bvh.path or "bvh", ", ".join(lost), variant)


def build_retarget_map(bvh: BvhMotion, body: SkinnedBody, *, unit: float = CMU_UNIT,
                       variant: str = "auto", scale_to_body: bool = True) -> RetargetMap:
    """Joint correspondence, rest alignments and root scale of ``bvh`` onto ``body``.

    A body joint named in the variant's table whose BVH joint is absent gets no source joint. For a
    limb joint (``CORE_JOINTS``: hips, knees, ankles, shoulders, elbows, wrists) that is an error,
    since the limb would stay frozen while the rest moves; any other such joint (spine, neck, head,
    collars, feet, hands) keeps its rest pose relative to its parent, and a warning names it.

    Raises:
        BodyModelError: the body lacks the pelvis or any hip/knee pair (needed to scale the motion).
        DataError: unknown variant, the BVH matches no naming, lacks a limb joint the body has, or
            its legs have no length in the rest pose (all-zero OFFSETs).
    """
    if variant == "auto":
        variant = detect_variant(bvh)
    if variant not in BVH_VARIANTS:
        raise DataError(f"BVH variant {variant!r} is unknown; expected auto, {', '.join(BVH_VARIANTS)}")
    table = BVH_VARIANTS[variant]
    rest = _Rest(bvh, body, table)
    if "pelvis" not in rest.pos:
        raise BodyModelError(
            f"body {body.hash}: no joint named 'pelvis' (or the BVH has no {table['pelvis'][0]!r}); "
            f"retargeting needs SMPL joint names, found {', '.join(body.joint_names[:6])}, ..."
        )
    _check_sources(bvh, body, rest, variant)
    segs = [s for s in _LEG_SEGMENTS if s[0] in rest.pos and s[1] in rest.pos]
    if not segs:
        raise BodyModelError(f"body {body.hash}: no hip/knee joints (left_hip, left_knee, ...) "
                             "to scale the BVH root trajectory")
    leg_body = sum(np.linalg.norm(rest.body_dir(*s)) for s in segs)
    leg_bvh = sum(np.linalg.norm(rest.bvh_x[rest.pos[b]] - rest.bvh_x[rest.pos[a]]) for a, b in segs)
    if scale_to_body and not (leg_bvh > ZERO_BONE and leg_body > ZERO_BODY_BONE):
        raise DataError(f"{bvh.path or 'bvh'}: rest leg length (hip→knee→ankle) is {leg_bvh:g} BVH units, "
                        f"{leg_body:g} m on the body; expected positive lengths to scale the root path "
                        "(are the OFFSETs all zero?)")
    J = body.num_joints
    bvh_pos, bvh_rot = np.full(J, -1, dtype=np.int64), np.full(J, -1, dtype=np.int64)
    align = np.broadcast_to(np.eye(3), (J, 3, 3)).copy()
    for j, name in enumerate(body.joint_names):  # parents precede children: leaves see their ancestors
        if name in rest.pos:
            bvh_pos[j] = rest.pos[name]
            bvh_rot[j] = bvh.names.index(table[name][1])
            align[j] = _alignment(rest, j, align)
    log.debug("BVH leg %.3f m (unit %g), body leg %.3f m", leg_bvh * unit, unit, leg_body)
    scale = leg_body / leg_bvh if scale_to_body else unit
    return RetargetMap(variant=variant, bvh_pos=bvh_pos, bvh_rot=bvh_rot, align=align,
                       scale=float(scale))


def retarget_bvh(bvh: BvhMotion, body: SkinnedBody, *, fps: float | None = None,
                 unit: float = CMU_UNIT, variant: str = "auto", scale_to_body: bool = True,
                 align_floor: bool = False) -> MotionSequence:
    """Pose sequence for ``body`` that follows ``bvh`` (world rotations of the mapped bones, root path).

    Args:
        bvh: the parsed motion (frames already selected).
        body: the target; its joints are found by SMPL name; unmapped joints keep their rest pose
            relative to their parent.
        fps: output frame rate (slerp/lerp resampling); None keeps the BVH rate.
        unit: metres per BVH unit. With ``scale_to_body`` the root path in metres is further scaled
            by the body/BVH leg-length ratio (hip→knee→ankle), so the unit cancels out; it then only
            serves the reported BVH leg length.
        variant: ``auto`` (detected from the names) or a key of ``BVH_VARIANTS``.
        scale_to_body: scale the root path to the body's legs (default) or only convert units.
        align_floor: shift the root path vertically by a constant so that the body's lowest foot
            joint touches down as high as the BVH's does (5th percentile over frames). Skeletons
            whose pelvis sits at another height above the feet (Anny's pelvis is ~9 cm higher
            relative to its legs than the CMU Hips) otherwise float or sink by that difference.

    Returns:
        MotionSequence with (T, J, 3) poses relative to the body's rest pose and (T, 3) transl such
        that the posed pelvis follows the scaled BVH pelvis (floor at the BVH's y = 0).

    Raises:
        DataError: the BVH is inconsistent, lacks a limb joint the body has (see
            ``build_retarget_map``, which also warns about other unmapped joints), has zero-length
            legs, or ``unit``/``fps`` is not a positive number or would resample out of bounds.
        NonFiniteError: the BVH or the result holds NaN or Inf.
        BodyModelError: the body lacks the SMPL joints retargeting needs.
    """
    where = bvh.path or "bvh"
    if not (unit > 0 and np.isfinite(unit)):
        raise DataError(f"{where}: unit {unit} m per BVH unit; expected a positive number")
    bvh.validate()
    m = build_retarget_map(bvh, body, unit=unit, variant=variant, scale_to_body=scale_to_body)
    W_bvh, x_bvh = bvh.world()  # (T, Jb, 3, 3), (T, Jb, 3)
    T, J = bvh.num_frames, body.num_joints
    parents = body.parents.tolist()
    W = np.zeros((T, J, 3, 3))
    for j in range(J):  # a loop over joints
        if m.bvh_rot[j] >= 0:
            W[:, j] = W_bvh[:, m.bvh_rot[j]] @ m.align[j]
        else:
            W[:, j] = W[:, parents[j]] if parents[j] >= 0 else np.eye(3)
    local = local_from_world(W, parents)
    local_t = torch.from_numpy(local)
    kin = forward_kinematics(None, body.joints.to(torch.float64), body.parents, rotations=local_t)
    pelvis = body.joint_index("pelvis")
    target = x_bvh[:, m.bvh_pos[pelvis]] * m.scale  # (T, 3) metres
    transl = target - kin.joints[:, pelvis].numpy()
    if align_floor:
        transl[:, 1] += _floor_shift(body, m, kin.joints.numpy() + transl[:, None], x_bvh)
    if not (np.isfinite(local).all() and np.isfinite(transl).all()):  # scipy would raise LinAlgError
        raise NonFiniteError(f"{where}: retargeted rotations or root path hold NaN or Inf; expected "
                             "finite values (BVH values too large?)")
    poses = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_rotvec().reshape(T, J, 3)
    log.debug("retarget %s (%s): %d frames, scale %.4f m/unit", bvh.path, m.variant, T, m.scale)
    seq = MotionSequence(
        poses=torch.from_numpy(poses), transl=torch.from_numpy(transl), fps=bvh.fps,
        joint_names=tuple(body.joint_names), body_hash=body.hash,
        name=Path(bvh.path).stem if bvh.path else "bvh",
    )
    return seq if fps is None or fps == seq.fps else resample_sequence(seq, fps, where=where)


def _floor_shift(body: SkinnedBody, m: RetargetMap, x_body: np.ndarray, x_bvh: np.ndarray) -> float:
    """Vertical shift (metres) matching the body's foot contacts to the BVH's (5th percentile)."""
    feet = [body.joint_names.index(n) for n in FOOT_JOINTS if n in body.joint_names
            and m.bvh_pos[body.joint_names.index(n)] >= 0]
    if not feet:
        return 0.0
    low_bvh = (x_bvh[:, m.bvh_pos[feet], 1] * m.scale).min(1)
    low_body = x_body[:, feet, 1].min(1)
    return float(np.percentile(low_bvh, FLOOR_PERCENTILE) - np.percentile(low_body, FLOOR_PERCENTILE))


def local_from_world(W: np.ndarray, parents: list[int]) -> np.ndarray:
    """(T, J, 3, 3) world rotations -> local rotations W_parentᵀ · W_j (the root keeps W)."""
    par = np.asarray(parents)
    local = W.copy()
    nonroot = par >= 0
    local[:, nonroot] = np.swapaxes(W[:, par[nonroot]], -1, -2) @ W[:, nonroot]
    return local


def resample_sequence(seq: MotionSequence, fps: float, *, where: str = "motion") -> MotionSequence:
    """Resample to ``fps``: slerp of each joint's rotation, lerp of transl, over the same time span.

    Frames that fall on a source frame are copied exactly (120 -> 30 fps is every 4th frame).

    Args:
        seq: a MotionSequence at ``seq.fps``.
        fps: the new frame rate, > 0.
        where: the source named in error messages.

    Returns:
        MotionSequence of floor(duration · fps) + 1 frames, duration = (T − 1) / seq.fps.

    Raises:
        DataError: ``fps`` or ``seq.fps`` is not a positive number, or the result would hold more
            than ``MAX_UPSAMPLE`` frames per source frame (checked before allocating).
    """
    if not (fps > 0 and np.isfinite(fps)):
        raise DataError(f"{where}: fps is {fps}; expected a positive number")
    if not (seq.fps > 0 and np.isfinite(seq.fps)):
        raise DataError(f"{where}: field 'fps' is {seq.fps}; expected a positive number")
    poses = seq.poses.detach().cpu().numpy().astype(np.float64)
    transl = seq.transl.detach().cpu().numpy().astype(np.float64)
    T, J = poses.shape[:2]
    ratio = seq.fps / fps
    if (T - 1) / MAX_UPSAMPLE > ratio * T:  # n − 1 > MAX_UPSAMPLE · T, not dividing by a tiny ratio
        raise DataError(f"{where}: resampling {T} frames from {seq.fps:g} to {fps:g} fps; expected at "
                        f"most {MAX_UPSAMPLE} output frames per source frame")
    n = int(np.floor((T - 1) / ratio + RESAMPLE_SNAP)) + 1
    s = np.arange(n) * ratio
    near = np.round(s)
    s = np.where(np.abs(s - near) < RESAMPLE_SNAP * np.maximum(1, s), near, s)
    i0 = np.clip(np.floor(s).astype(np.int64), 0, T - 1)
    a = s - i0  # (n,) in [0, 1]
    i1 = np.minimum(i0 + 1, T - 1)
    r0 = Rotation.from_rotvec(poses[i0].reshape(-1, 3))
    r1 = Rotation.from_rotvec(poses[i1].reshape(-1, 3))
    rel = (r0.inv() * r1).as_rotvec()  # (n*J, 3)
    aj = np.repeat(a, J)[:, None]
    out = (r0 * Rotation.from_rotvec(aj * rel)).as_rotvec().reshape(n, J, 3)
    out = np.where((a == 0)[:, None, None], poses[i0], out)
    tr = (1 - a)[:, None] * transl[i0] + a[:, None] * transl[i1]
    return MotionSequence(poses=torch.from_numpy(out), transl=torch.from_numpy(tr), fps=float(fps),
                          joint_names=seq.joint_names, body_hash=seq.body_hash, name=seq.name)
