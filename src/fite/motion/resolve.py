"""One resolver for the motions a command takes: a BVH file, a motion ``.npz``, a procedural name, or
several of them played one after another (``walk+range-of-motion:22.5+cmu_131_01.bvh``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from fite.errors import ConfigError, DataError
from fite.motion.sequence import MotionSequence
from fite.motion.spec import PART_SEPARATOR, motion_label, motion_parts, split_seconds

__all__ = ["resolve_motion", "motion_parts", "motion_label", "concatenate_motions", "TRANSITION_S"]

TRANSITION_S = 0.5
"""Seconds of blended poses inserted between the parts of a compound motion, so that the body (and a
simulated garment) never jumps from one part's last pose to the next part's first."""


def _resolve_one(text: str, body, *, fps: float, seconds: float) -> MotionSequence:
    from fite.motion.procedural import list_procedural, procedural_motion

    if text.lower().endswith(".bvh"):
        from fite.motion.bvh import read_bvh
        from fite.motion.retarget import retarget_bvh

        if not Path(text).is_file():
            raise DataError(f"{text}: BVH file not found")
        return retarget_bvh(read_bvh(text), body, fps=fps)
    if text.lower().endswith(".npz"):
        seq = MotionSequence.load(text, body=body)
        if abs(seq.fps - fps) > 1e-6 * fps:
            raise DataError(f"{text}: field 'fps' is {seq.fps:g}; expected {fps:g} to play it after the other parts")
        return seq
    name, own_seconds = split_seconds(text)
    if name in list_procedural():
        return procedural_motion(name, body, seconds=own_seconds or seconds, fps=fps)
    raise ConfigError(f"motion {text!r}: expected a .bvh file, a motion .npz or a procedural name "
                      f"({', '.join(list_procedural())}), optionally NAME:SECONDS, or parts joined by "
                      f"'{PART_SEPARATOR}'")


def resolve_motion(motion, body, *, fps: float = 30.0, seconds: float = 4.0) -> MotionSequence:
    """A MotionSequence for ``body``: as given, a ``.bvh`` (retargeted, resampled to ``fps``), a motion
    ``.npz`` made for this body, a procedural motion name (``seconds`` long, or ``NAME:SECONDS``), or
    parts of these joined by ``+``, played in order with :data:`TRANSITION_S` of blended poses between."""
    if isinstance(motion, MotionSequence):
        motion.validate()
        motion.check_body(body)
        return motion
    seqs = [_resolve_one(p, body, fps=fps, seconds=seconds) for p in motion_parts(str(motion))]
    if len(seqs) == 1:
        return seqs[0]
    return concatenate_motions(seqs, transition_frames=int(round(TRANSITION_S * fps)))


def _blend(a: MotionSequence, b: MotionSequence, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` poses from ``a``'s last to ``b``'s first (both excluded): per joint the geodesic between
    the two rotations, eased in and out, and the root translation eased the same way."""
    t = (np.arange(1, n + 1) / (n + 1))
    s = t * t * (3 - 2 * t)  # smoothstep: no velocity jump at either end of the transition
    r0 = Rotation.from_rotvec(a.poses[-1].detach().cpu().double().numpy())  # (J,)
    r1 = Rotation.from_rotvec(b.poses[0].detach().cpu().double().numpy())
    delta = (r0.inv() * r1).as_rotvec()  # (J, 3), each within [0, pi]
    J = delta.shape[0]
    steps = Rotation.from_rotvec((s[:, None, None] * delta[None]).reshape(-1, 3))
    poses = (Rotation.from_rotvec(np.tile(r0.as_rotvec(), (n, 1))) * steps).as_rotvec().reshape(n, J, 3)
    x0, x1 = a.transl[-1].detach().cpu().double().numpy(), b.transl[0].detach().cpu().double().numpy()
    transl = x0[None] + s[:, None] * (x1 - x0)[None]
    return torch.from_numpy(poses), torch.from_numpy(transl)


def concatenate_motions(seqs: list[MotionSequence], *, transition_frames: int = 15) -> MotionSequence:
    """The sequences played one after another, with ``transition_frames`` blended poses between each
    pair; all must share the body and the frame rate."""
    if not seqs:
        raise ConfigError("concatenate_motions: no sequences given")
    first = seqs[0]
    for s in seqs[1:]:
        if s.body_hash != first.body_hash or tuple(s.joint_names) != tuple(first.joint_names):
            raise DataError(f"motion {s.name!r}: made for body {s.body_hash}, not {first.body_hash}; "
                            "the parts of a motion must pose the same body")
        if abs(s.fps - first.fps) > 1e-6 * first.fps:
            raise DataError(f"motion {s.name!r}: {s.fps:g} fps, not {first.fps:g}; the parts must share a frame rate")
    poses, transl = [first.poses.detach().cpu()], [first.transl.detach().cpu()]
    for a, b in zip(seqs, seqs[1:], strict=False):
        if transition_frames > 0:
            p, x = _blend(a, b, transition_frames)
            poses.append(p.to(first.poses.dtype))
            transl.append(x.to(first.transl.dtype))
        poses.append(b.poses.detach().cpu().to(first.poses.dtype))
        transl.append(b.transl.detach().cpu().to(first.transl.dtype))
    name = PART_SEPARATOR.join(s.name or "motion" for s in seqs)
    return MotionSequence(torch.cat(poses), torch.cat(transl), first.fps, tuple(first.joint_names),
                          first.body_hash, name).validate(where=f"motion {name!r}")
