"""Procedural motions (walk, arm swing, squat, torso twist, range of motion, …) for any body with SMPL joint names.

Each motion is a set of smooth periodic joint-angle curves in SMPL's world-aligned local axes, as if
the body rested in its T-pose (``body.tpose``): knee flexion is +X, hip flexion −X, a forward arm
swing −X, a twist about +Y. The curves are applied on top of a natural standing pose (arms lowered
65° from the T-pose, elbows slightly bent) and converted to poses relative to the body's own rest
pose, so they look the same on a body that rests in an A-pose. The root keeps the lowest foot joint
at its standing height (feet on the ground), and motions other than the walk keep the feet in place
horizontally. Everything is deterministic.

``range-of-motion`` moves through 18 key poses, each blended into the next (standing, arms raised
sideways, overhead and crossed, a reach, a forward bend, side bends and twists both ways, knee raises,
a deep squat, legs raised sideways, walking strides, a head nod and turn), so that frames taken
anywhere in it span what a body does; ``jumping-jacks`` combines arms overhead with legs apart,
which the range of motion shows only one at a time (a motion to test on).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from fite.body.kinematics import forward_kinematics
from fite.body.skinned_body import SkinnedBody
from fite.errors import BodyModelError, ConfigError
from fite.motion.retarget import local_from_world
from fite.motion.sequence import MotionSequence

ARM_DROP = math.radians(65.0)  # standing pose: arms lowered from the T-pose
ELBOW_BEND = math.radians(12.0)  # standing pose: relaxed elbows
_FOOT_JOINTS = ("left_ankle", "right_ankle", "left_foot", "right_foot")

Curves = dict[str, np.ndarray]  # SMPL joint name -> (T, 3) axis-angle, T-pose world-aligned axes
CurveStack = Curves | list[Curves]  # a list is applied in order (each rotation after the previous)


def _x(a: np.ndarray) -> np.ndarray:
    return np.stack([a, np.zeros_like(a), np.zeros_like(a)], -1)


def _y(a: np.ndarray) -> np.ndarray:
    return np.stack([np.zeros_like(a), a, np.zeros_like(a)], -1)


def _standing(T: int) -> Curves:
    """Arms lowered by ARM_DROP about ∓Z, elbows bent forward about ∓Y (left arm along +X in T)."""
    one = np.ones(T)
    z = np.zeros(T)
    return {
        "left_shoulder": np.stack([z, z, -ARM_DROP * one], -1),
        "right_shoulder": np.stack([z, z, ARM_DROP * one], -1),
        "left_elbow": np.stack([z, -ELBOW_BEND * one, z], -1),
        "right_elbow": np.stack([z, ELBOW_BEND * one, z], -1),
    }


def _walk(phi: np.ndarray) -> Curves:
    flex_l = 0.40 * np.sin(phi) + 0.05  # hip flexion (thigh forward), radians
    flex_r = -0.40 * np.sin(phi) + 0.05
    knee = lambda p: 0.05 + 0.9 * ((1 + np.cos(p - 0.4)) / 2) ** 2  # peak in early swing, ≥ 0
    return {
        "left_hip": _x(-flex_l), "right_hip": _x(-flex_r),
        "left_knee": _x(knee(phi)), "right_knee": _x(knee(phi + np.pi)),
        "left_ankle": _x(-0.12 * np.sin(phi)), "right_ankle": _x(0.12 * np.sin(phi)),
        "pelvis": _y(0.08 * np.sin(phi)), "spine2": _y(-0.05 * np.sin(phi)),
        "spine3": _y(-0.05 * np.sin(phi)),
        "left_shoulder": _x(0.35 * np.sin(phi)), "right_shoulder": _x(-0.35 * np.sin(phi)),
    }


def _arm_swing(phi: np.ndarray) -> Curves:
    bend = 0.15 + 0.35 * (1 - np.cos(phi)) / 2
    return {
        "left_shoulder": _x(-0.7 * np.sin(phi)), "right_shoulder": _x(0.7 * np.sin(phi)),
        "left_elbow": np.stack([0 * phi, -bend, 0 * phi], -1),
        "right_elbow": np.stack([0 * phi, bend, 0 * phi], -1),
        "spine3": _y(0.08 * np.sin(phi)),
    }


def _squat(phi: np.ndarray) -> Curves:
    s = (1 - np.cos(phi)) / 2  # 0 standing -> 1 deepest
    hip, knee = 1.5 * s, 1.9 * s
    return {
        "left_hip": _x(-hip), "right_hip": _x(-hip),
        "left_knee": _x(knee), "right_knee": _x(knee),
        "left_ankle": _x(hip - knee), "right_ankle": _x(hip - knee),  # feet stay flat
        "spine1": _x(0.30 * s), "spine2": _x(0.10 * s),  # lean forward for balance
        "left_shoulder": _x(-1.0 * s), "right_shoulder": _x(-1.0 * s),  # arms forward
    }


A_POSE_ARMS = math.radians(45.0)  # calibration pose: arms 45° below the T-pose
A_POSE_LEGS = math.radians(15.0)  # calibration pose: each leg 15° out, as in the canonical Da-pose


def _z(a: np.ndarray) -> np.ndarray:
    return np.stack([np.zeros_like(a), np.zeros_like(a), a], -1)


def _a_pose(phi: np.ndarray) -> Curves:
    """Held still: arms raised from the standing pose to 45° below horizontal, legs spread."""
    one = np.ones_like(phi)
    arms = (ARM_DROP - A_POSE_ARMS) * one
    return {"left_shoulder": _z(arms), "right_shoulder": _z(-arms),
            "left_hip": _z(A_POSE_LEGS * one), "right_hip": _z(-A_POSE_LEGS * one)}


def _pair(name: str, left: np.ndarray, right: np.ndarray) -> Curves:
    return {f"left_{name}": left, f"right_{name}": right}


def _rom_keys() -> list[list[Curves]]:
    """The range-of-motion key poses, in order; each is [first, second] constant curve sets (T = 1)."""
    up = ARM_DROP + math.radians(77.0)  # arms from the standing pose to 77° above horizontal
    one = np.ones(1)
    c = lambda v: v * one  # noqa: E731  (a constant curve of one frame)

    def stride(sign: float) -> Curves:
        return {**_pair("hip", _x(c(-0.45 * sign)), _x(c(0.45 * sign))),
                **_pair("knee", _x(c(0.15 + 0.35 * (sign < 0))), _x(c(0.15 + 0.35 * (sign > 0)))),
                **_pair("shoulder", _x(c(0.35 * sign)), _x(c(-0.35 * sign))), "spine2": _y(c(-0.08 * sign))}

    return [
        [{}, {}],  # standing
        [_pair("shoulder", _z(c(up)), _z(c(-up))), {}],  # arms raised sideways
        [{**_pair("shoulder", _x(c(-2.6)), _x(c(-2.6))), **_pair("elbow", _y(c(-0.6)), _y(c(0.6)))}, {}],
        [{**_pair("shoulder", _x(c(-2.4)), _x(c(0.8))), "spine3": _y(c(0.3))}, {}],  # reach
        [{**_pair("shoulder", _x(c(-1.1)), _x(c(-1.1))), **_pair("elbow", _y(c(-1.0)), _y(c(1.0)))},
         _pair("shoulder", _y(c(-1.0)), _y(c(1.0)))],  # arms crossed in front
        [{"pelvis": _x(c(0.5)), **_pair("hip", _x(c(-0.5)), _x(c(-0.5))), "spine1": _x(c(0.3)),
          "spine2": _x(c(0.3)), "spine3": _x(c(0.3))}, {}],  # forward bend
        [{"spine1": _z(c(0.2)), "spine2": _z(c(0.2)), "spine3": _z(c(0.2))}, {}],  # side bends
        [{"spine1": _z(c(-0.2)), "spine2": _z(c(-0.2)), "spine3": _z(c(-0.2))}, {}],
        [{"pelvis": _y(c(0.1)), "spine1": _y(c(0.25)), "spine2": _y(c(0.25)), "spine3": _y(c(0.25)),
          "neck": _y(c(-0.2))}, {}],  # twists
        [{"pelvis": _y(c(-0.1)), "spine1": _y(c(-0.25)), "spine2": _y(c(-0.25)), "spine3": _y(c(-0.25)),
          "neck": _y(c(0.2))}, {}],
        [{"left_hip": _x(c(-1.5)), "left_knee": _x(c(1.7))}, {}],  # knee raises
        [{"right_hip": _x(c(-1.5)), "right_knee": _x(c(1.7))}, {}],
        [{k: v[:1] for k, v in _squat(np.full(1, np.pi)).items()}, {}],  # the deepest squat
        [{"left_hip": _z(c(0.6))}, {}],  # legs raised sideways
        [{"right_hip": _z(c(-0.6))}, {}],
        [stride(1.0), {}],  # walking strides
        [stride(-1.0), {}],
        [{"neck": _x(c(0.35)), "head": _y(c(0.6))}, {}],  # head nod and turn
    ]


ROM_KEY_S = 1.25  # seconds from one range-of-motion key pose to the next


def _range_of_motion(phi: np.ndarray) -> list[Curves]:
    """The key poses one after another, each blended into the next (cos² weights summing to 1)."""
    keys = _rom_keys()
    K = len(keys)
    pos = (phi / (2 * np.pi)) % 1.0 * K  # key k is held fully at pos = k
    k0 = np.floor(pos).astype(np.int64) % K
    frac = pos - np.floor(pos)
    w1 = np.sin(0.5 * np.pi * frac) ** 2  # weight of the next key
    stages: list[Curves] = [{}, {}]
    for k, key in enumerate(keys):
        w = np.where(k0 == k, 1.0 - w1, 0.0) + np.where((k0 + 1) % K == k, w1, 0.0)
        for stage, curves in zip(stages, key, strict=True):
            for name, aa in curves.items():
                stage[name] = stage.get(name, 0.0) + w[:, None] * aa
    return stages


def _jumping_jacks(phi: np.ndarray) -> Curves:
    """Arms overhead sideways and legs apart at once (without leaving the ground)."""
    s = (1 - np.cos(phi)) / 2
    up = ARM_DROP + math.radians(70.0)
    return {**_pair("shoulder", _z(up * s), _z(-up * s)), **_pair("hip", _z(0.35 * s), _z(-0.35 * s)),
            **_pair("elbow", _y(-0.3 * s), _y(0.3 * s))}


def _torso_twist(phi: np.ndarray) -> Curves:
    w = np.sin(phi)
    return {
        "pelvis": _y(0.06 * w), "spine1": _y(0.22 * w), "spine2": _y(0.22 * w),
        "spine3": _y(0.22 * w), "neck": _y(-0.15 * w),
        "left_shoulder": _x(0.15 * w), "right_shoulder": _x(0.15 * w),
    }


@dataclass(frozen=True)
class _Motion:
    description: str
    period_s: float
    curves: Callable[[np.ndarray], CurveStack]
    required: tuple[str, ...]
    planted: bool  # keep the feet in place horizontally


_MOTIONS: dict[str, _Motion] = {
    "walk": _Motion("walk forward, 1.2 s per stride, arms swinging", 1.2, _walk,
                    ("pelvis", "left_hip", "right_hip", "left_knee", "right_knee"), False),
    "arm-swing": _Motion("standing, arms swinging forward and back", 2.0, _arm_swing,
                         ("pelvis", "left_shoulder", "right_shoulder"), True),
    "squat": _Motion("squat down and back up, 3 s per squat", 3.0, _squat,
                     ("pelvis", "left_hip", "right_hip", "left_knee", "right_knee"), True),
    "a-pose": _Motion("standing still in an A-pose, arms 45° down, legs 15° apart (a scan session's "
                      "calibration pose)", 1.0, _a_pose, ("pelvis", "left_hip", "right_hip"), True),
    "torso-twist": _Motion("standing, torso turning left and right", 2.0, _torso_twist,
                           ("pelvis", "spine1"), True),
    "range-of-motion": _Motion(
        f"18 key poses {ROM_KEY_S:g} s apart, each blended into the next: standing, arms sideways up, "
        "overhead, a reach, arms crossed, a forward bend, side bends, twists, knee raises, a deep squat, "
        "legs sideways, walking strides, a head nod and turn", 18 * ROM_KEY_S, _range_of_motion,
        ("pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_shoulder", "right_shoulder",
         "spine1"), True),
    "jumping-jacks": _Motion("arms overhead sideways and legs apart together, 1.2 s per jack", 1.2,
                             _jumping_jacks, ("pelvis", "left_hip", "right_hip", "left_shoulder",
                                              "right_shoulder"), True),
}


def list_procedural() -> dict[str, str]:
    """Procedural motion names with a one-line description each."""
    return {name: m.description for name, m in _MOTIONS.items()}


def procedural_period(name: str) -> float:
    """Seconds per cycle of motion ``name``."""
    return _get(name).period_s


def _get(name: str) -> _Motion:
    if name not in _MOTIONS:
        raise ConfigError(f"procedural motion {name!r} is unknown; expected one of {', '.join(_MOTIONS)}")
    return _MOTIONS[name]


def _world_rotations(local: np.ndarray, parents: list[int]) -> np.ndarray:
    """(T, J, 3, 3) local rotations -> world rotations (a loop over joints)."""
    W = np.empty_like(local)
    for j, p in enumerate(parents):
        W[:, j] = local[:, j] if p < 0 else W[:, p] @ local[:, j]
    return W


def _tpose_relative(curves: list[Curves], body: SkinnedBody, T: int) -> np.ndarray:
    """Local rotations (T, J, 3, 3) in T-pose-rest terms: each curve applied after the previous."""
    R = np.broadcast_to(np.eye(3), (T, body.num_joints, 3, 3)).copy()
    for c in curves:
        for name, aa in c.items():
            if name in body.joint_names:
                j = body.joint_names.index(name)
                R[:, j] = Rotation.from_rotvec(aa).as_matrix() @ R[:, j]
    return R


def procedural_motion(name: str, body: SkinnedBody, *, seconds: float = 4.0,
                      fps: float = 30.0) -> MotionSequence:
    """A procedural motion for ``body``.

    Args:
        name: one of ``list_procedural()``.
        body: the body; joints are found by SMPL name (missing optional ones are left at rest).
        seconds: duration; the sequence has round(seconds · fps) frames, at least 1.
        fps: frames per second.

    Returns:
        MotionSequence with (T, J, 3) poses relative to the body's rest pose and (T, 3) transl.

    Raises:
        ConfigError: unknown name or a non-positive duration or rate.
        BodyModelError: the body lacks a joint the motion needs.
    """
    motion = _get(name)
    if not (seconds > 0 and fps > 0 and np.isfinite(seconds) and np.isfinite(fps)):
        raise ConfigError(f"procedural motion: seconds={seconds}, fps={fps}; expected positive numbers")
    missing = [j for j in motion.required if j not in body.joint_names]
    if missing:
        raise BodyModelError(f"body {body.hash}: procedural motion {name!r} needs joint(s) "
                             f"{', '.join(missing)}, which the body lacks")
    T = max(1, int(round(seconds * fps)))
    t = np.arange(T) / fps
    phi = 2 * np.pi * t / motion.period_s
    parents = body.parents.tolist()
    joints = body.joints.detach().cpu().to(torch.float64)
    tpose = body.tpose.detach().cpu().to(torch.float64)
    W_T = forward_kinematics(tpose[None], joints, body.parents).G[0, :, :3, :3].numpy()  # (J, 3, 3)

    def to_rest(curves: list[Curves], n: int) -> np.ndarray:
        W = _world_rotations(_tpose_relative(curves, body, n), parents) @ W_T
        return local_from_world(W, parents)  # (n, J, 3, 3) relative to the body's rest pose

    extra = motion.curves(phi)
    local = to_rest([_standing(T), *(extra if isinstance(extra, list) else [extra])], T)
    stand = to_rest([_standing(1)], 1)
    x = forward_kinematics(None, joints, body.parents, rotations=torch.from_numpy(local)).joints.numpy()
    x0 = forward_kinematics(None, joints, body.parents, rotations=torch.from_numpy(stand)).joints.numpy()
    transl = np.zeros((T, 3))
    feet = [body.joint_names.index(n) for n in _FOOT_JOINTS if n in body.joint_names]
    if feet:
        transl[:, 1] = x0[0, feet, 1].min() - x[:, feet, 1].min(1)  # lowest foot joint on the ground
        if motion.planted:
            transl[:, [0, 2]] = x0[0, feet][:, [0, 2]].mean(0) - x[:, feet][:, :, [0, 2]].mean(1)
    if name == "walk":
        legs = [("left_hip", "left_knee"), ("left_knee", "left_ankle")]
        leg = sum(float(np.linalg.norm(joints[body.joint_names.index(b)] - joints[body.joint_names.index(a)]))
                  for a, b in legs if a in body.joint_names and b in body.joint_names)
        # In stance the hip passes over the planted foot from 0.45 rad in front to 0.35 behind.
        speed = leg * (math.sin(0.45) + math.sin(0.35)) / (motion.period_s / 2)
        transl[:, 2] = speed * t
    poses = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_rotvec().reshape(T, body.num_joints, 3)
    return MotionSequence(poses=torch.from_numpy(poses), transl=torch.from_numpy(transl), fps=float(fps),
                          joint_names=tuple(body.joint_names), body_hash=body.hash, name=name)
