"""Everything that talks to the ``anny`` package: model construction, axis change, skeleton mapping onto
SMPL's 24 joints, the derived T-pose, and anny's own forward pass for fite poses.

Anny's frame is Z up, facing −Y, metres (its loader scales MakeHuman's decimetres by 0.1 and turns Y up into
Z up). fite's canonical frame is Y up, +Z front, +X the body's left, so a point maps as
(x, y, z)_anny → (x, z, −y): ``p_fite = AXIS_CHANGE @ p_anny`` (a proper rotation, so face orientation and
handedness survive), and a rotation as ``R_fite = AXIS_CHANGE @ R_anny @ AXIS_CHANGE.T``.

The rig is anny's ``cmu_mb`` (MotionBuilder names) with seven bones removed; anny's rig filter hands each
removed bone's weights to its nearest kept ancestor (LThumb → LeftHand = the wrist, LeftHandFinger1 →
LeftFingerBase = the hand, L/RHipJoint → Hips, Neck1 → Neck). The remaining 24 bones map one-to-one onto
SMPL's joints (``SMPL_FROM_MB``) with SMPL's parents.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from fite._util.deps import require
from fite.body.phenotypes import PHENOTYPE_NAMES, PHENOTYPE_RANGES  # noqa: F401 (re-exported)
from fite.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle, rotation_between
from fite.body.skinned_body import SMPL_JOINT_NAMES, SMPL_PARENTS, SkinnedBody
from fite.errors import BodyModelError

log = logging.getLogger(__name__)

FEATURE = "the embedded Anny body"
ANNY_RIG = "cmu_mb"
BONES_TO_REMOVE = ("LHipJoint", "RHipJoint", "LThumb", "RThumb", "LeftHandFinger1", "RightHandFinger1", "Neck1")
BODY_TOPOLOGY = "anny-noeyes-notongue"
# Deviation ("makehuman topology"): the eye and tongue faces are left out. The 19158 vertices,
# their weights and blend shapes are the same as with eyes, and anny then reuses the body topology's
# source data (one cold load instead of two: about 50 s and 0.5 GB of cache saved).
MAKEHUMAN_TOPOLOGY = "makehuman-noeyes-notongue-tris"
TOPOLOGIES = {"body": BODY_TOPOLOGY, "makehuman": MAKEHUMAN_TOPOLOGY}
# SMPL joint (in SMPL_JOINT_NAMES order) <- MotionBuilder bone of anny's cmu_mb rig.
SMPL_FROM_MB = (
    "Hips", "LeftUpLeg", "RightUpLeg", "LowerBack", "LeftLeg", "RightLeg", "Spine", "LeftFoot",
    "RightFoot", "Spine1", "LeftToeBase", "RightToeBase", "Neck", "LeftShoulder", "RightShoulder", "Head",
    "LeftArm", "RightArm", "LeftForeArm", "RightForeArm", "LeftHand", "RightHand", "LeftFingerBase",
    "RightFingerBase",
)
AXIS_CHANGE = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # p_fite = C p_anny
# T-pose targets (canonical frame): (joint, child whose direction is aligned, target direction).
_TPOSE_CHAINS = (
    ("left_shoulder", "left_elbow", (1.0, 0.0, 0.0)),
    ("left_elbow", "left_wrist", (1.0, 0.0, 0.0)),
    ("right_shoulder", "right_elbow", (-1.0, 0.0, 0.0)),
    ("right_elbow", "right_wrist", (-1.0, 0.0, 0.0)),
    ("left_hip", "left_knee", (0.0, -1.0, 0.0)),
    ("left_knee", "left_ankle", (0.0, -1.0, 0.0)),
    ("right_hip", "right_knee", (0.0, -1.0, 0.0)),
    ("right_knee", "right_ankle", (0.0, -1.0, 0.0)),
)


def anny_cache_dir() -> Path:
    """Folder where anny caches its built model data and fite caches its built bodies.

    ``$FITE_ANNY_CACHE`` if set; else, when fite runs from a source checkout (an editable install), the
    checkout's git-ignored ``.cache/anny``, so the project's cache stays with the project whatever the
    working directory; else ``~/.cache/fite/anny``. Anny's own default, ``~/.cache/anny``, is never used.
    """
    env = os.environ.get("FITE_ANNY_CACHE")
    if env:
        return Path(env).expanduser().resolve()
    checkout = Path(__file__).resolve().parents[3]  # <checkout>/src/fite/body/anny_rig.py
    if (checkout / "pyproject.toml").is_file() and (checkout / "src" / "fite").is_dir():
        return checkout / ".cache" / "anny"
    return Path.home() / ".cache" / "fite" / "anny"


def import_anny():
    """Import anny lazily and point its cache at :func:`anny_cache_dir`."""
    anny = require("anny", feature=FEATURE)
    paths = require("anny.paths", feature=FEATURE)
    cache = anny_cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    paths.set_anny_cache_path(cache)
    return anny


def anny_version() -> str:
    """The installed anny version, read from package metadata (no import: cached builds skip anny)."""
    import importlib.metadata

    try:
        return importlib.metadata.version("anny")
    except importlib.metadata.PackageNotFoundError:
        return str(getattr(import_anny(), "__version__", "unknown"))  # raises MissingDependencyError


def check_phenotype(phenotype: dict[str, float]) -> dict[str, float]:
    """Fill defaults (0.5; age 2/3) and check names and ranges; returns a plain float dict."""
    unknown = sorted(set(phenotype) - set(PHENOTYPE_NAMES))
    if unknown:
        raise BodyModelError(
            f"anny phenotype: unknown name(s) {', '.join(unknown)}; expected some of {', '.join(PHENOTYPE_NAMES)}"
        )
    out = {}
    for name in PHENOTYPE_NAMES:
        value = float(phenotype.get(name, 2 / 3 if name == "age" else 0.5))
        lo, hi = PHENOTYPE_RANGES[name]
        if not (math.isfinite(value) and lo - 1e-12 <= value <= hi + 1e-12):
            raise BodyModelError(f"anny phenotype: {name!r} is {value}; expected a number in [{lo:.4g}, {hi:.4g}]")
        out[name] = value
    return out


@functools.lru_cache(maxsize=1)
def make_anny_model(topology: str):
    """anny's model for ``topology`` ("body" or "makehuman"): cmu_mb rig minus BONES_TO_REMOVE, dense LBS,
    all 11 phenotypes, original (uncompacted) blend shapes, float64. Cold: about 50 s; cached: seconds."""
    import dataclasses

    anny = import_anny()
    models = require("anny.models", feature=FEATURE)
    rig = dataclasses.replace(models.RigConfig.from_string(ANNY_RIG), bones_to_remove=frozenset(BONES_TO_REMOVE))
    log.info("building anny model (rig %s, topology %s) with cache %s", ANNY_RIG, TOPOLOGIES[topology],
             anny_cache_dir())
    model = anny.Anny(rig=rig, topology=TOPOLOGIES[topology], phenotypes="all", skinning_method="lbs",
                      phenotype_blendshapes="original", pose_parameterization="local-ref")
    if model.reference_bone_orientations is not None or not model.root_identity_orientation:
        raise BodyModelError(f"anny {anny_version()}: the {ANNY_RIG} rig has reference bone orientations or a "
                             "rotated root; fite's pose mapping expects neither")
    return model


def smpl_permutation(bone_labels: list[str], bone_parents: list[int]) -> list[int]:
    """anny bone index of each SMPL joint; checks that the mapped tree is SMPL's."""
    missing = [b for b in SMPL_FROM_MB if b not in bone_labels]
    if missing or len(bone_labels) != len(SMPL_FROM_MB):
        raise BodyModelError(f"anny rig {ANNY_RIG}: bones {bone_labels} do not map onto SMPL's 24 joints "
                             f"(missing {missing})")
    perm = [bone_labels.index(b) for b in SMPL_FROM_MB]
    inv = {a: j for j, a in enumerate(perm)}
    parents = tuple(-1 if bone_parents[a] < 0 else inv[bone_parents[a]] for a in perm)
    if parents != SMPL_PARENTS:
        raise BodyModelError(f"anny rig {ANNY_RIG}: mapped parents {parents} differ from SMPL's {SMPL_PARENTS}")
    return perm


def derive_tpose(joints: Tensor, parents: Tensor | tuple[int, ...], names: tuple[str, ...]) -> Tensor:
    """Rest → T-pose rotations by bone-direction alignment.

    Upper arms and forearms go to ±X (left arm +X), thighs and shins straight down (−Y); hands and feet
    follow (local identity), every other joint stays at 0. Each rotation is the smallest one taking the
    bone's direction, as already turned by its ancestors, to its target; it is applied in the parent's
    posed frame, so children account for their parents' rotations.

    Args:
        joints: (J, 3) float rest joint positions, canonical frame.
        parents: (J,) parent index per joint.
        names: J joint names (SMPL names).

    Returns:
        tpose: (J, 3) axis-angle, joints' dtype, world-aligned local rotations relative to the rest pose.
    """
    par = [int(p) for p in (parents.tolist() if isinstance(parents, Tensor) else parents)]
    J = len(par)
    local = torch.eye(3, dtype=joints.dtype).repeat(J, 1, 1)  # (J, 3, 3)
    world = torch.eye(3, dtype=joints.dtype).repeat(J, 1, 1)
    targets = {names.index(a): (names.index(b), t) for a, b, t in _TPOSE_CHAINS}
    for j in range(J):
        G_p = world[par[j]] if par[j] >= 0 else torch.eye(3, dtype=joints.dtype)
        if j in targets:
            child, target = targets[j]
            d = G_p @ (joints[child] - joints[j])  # bone direction after the ancestors' rotations
            W = rotation_between(d, torch.tensor(target, dtype=joints.dtype))
            local[j] = G_p.T @ W @ G_p  # world rotation W, expressed as a local one
        world[j] = G_p @ local[j]
    return matrix_to_axis_angle(local)


def body_from_model(model, phenotype: dict[str, float], topology: str) -> tuple[SkinnedBody, Tensor]:
    """Rest body of ``phenotype`` from an anny model, in fite's frame and SMPL's joint order.

    Returns:
        body: the SkinnedBody (float64, triangles, dense weights).
        base_index: (V,) int64 MakeHuman (hm08) vertex index of each vertex.
    """
    with torch.no_grad():
        out = model(phenotype_kwargs=dict(phenotype))
    C = torch.from_numpy(AXIS_CHANGE)
    perm = smpl_permutation(list(model.bone_labels), list(model.bone_parents))
    v = out["rest_vertices"][0].to(torch.float64) @ C.T  # (V, 3)
    joints = out["rest_bone_heads"][0].to(torch.float64)[perm] @ C.T  # (J, 3)
    w = model.dense_vertex_bone_weights.to(torch.float64)[:, perm]  # (V, J)
    sums = w.sum(1, keepdim=True)
    if bool((sums <= 0).any()) or float((sums - 1).abs().max()) > 1e-6:
        raise BodyModelError(f"anny {topology} topology: weight rows sum to [{float(sums.min()):.3g}, "
                             f"{float(sums.max()):.3g}]; expected 1")
    w = w / sums
    faces = torch.as_tensor(model.faces, dtype=torch.int64)
    if faces.shape[1] != 3:
        faces = model.get_triangular_faces().to(torch.int64)
    parents = torch.tensor(SMPL_PARENTS, dtype=torch.int64)
    source = json.dumps({
        "model": "anny", "anny_version": anny_version(), "rig": ANNY_RIG, "bones_removed": list(BONES_TO_REMOVE),
        "topology": TOPOLOGIES[topology], "phenotype": phenotype,
    }, sort_keys=True)
    body = SkinnedBody(
        vertices=v.contiguous(), faces=faces.contiguous(), weights=w.contiguous(), joints=joints.contiguous(),
        parents=parents, joint_names=SMPL_JOINT_NAMES, tpose=derive_tpose(joints, parents, SMPL_JOINT_NAMES),
        source=source,
    ).validate(where=f"anny {topology} body")
    base_index = torch.as_tensor(model.base_mesh_vertex_indices, dtype=torch.int64).clone()
    return body, base_index


def fite_pose_to_anny(pose: Tensor, perm: list[int], root_head: Tensor) -> Tensor:
    """fite poses → anny 'local-ref' delta transforms.

    With no reference bone orientations, anny's 'local-ref' delta of a bone is a world-aligned rotation
    about its head in the parent's posed frame (SMPL's convention), and the root's delta is its world pose.
    So each rotation is conjugated into anny's frame and the root's delta carries its rest head.

    Args:
        pose: (B, J, 3) float64 axis-angle in fite's convention and SMPL joint order.
        perm: anny bone index of each fite joint (``smpl_permutation``).
        root_head: (3,) anny root bone head in anny's frame.

    Returns:
        (B, J, 4, 4) anny delta transforms in anny's bone order.
    """
    C = torch.from_numpy(AXIS_CHANGE).to(pose.dtype)
    R = C.T @ axis_angle_to_matrix(pose) @ C  # (B, J, 3, 3) in anny's frame
    B, J = pose.shape[:2]
    D = torch.eye(4, dtype=pose.dtype).repeat(B, J, 1, 1)
    D[:, perm, :3, :3] = R
    D[:, perm[0], :3, 3] = root_head.to(pose.dtype)
    return D


def anny_forward_vertices(phenotype: dict[str, float], pose: Tensor, topology: str = "body") -> Tensor:
    """anny's own forward pass (its dense LBS and FK) for fite poses, in fite's frame.

    Used to check that fite's LBS of the extracted body equals anny's model.

    Args:
        phenotype: phenotype values (missing names take the defaults of ``check_phenotype``).
        pose: (B, J, 3) or (J, 3) axis-angle poses in fite's convention and SMPL joint order.
        topology: "body" (anny-noeyes-notongue) or "makehuman".

    Returns:
        (B, V, 3) (or (V, 3)) float64 posed vertices, canonical frame, metres.
    """
    if topology not in TOPOLOGIES:
        raise BodyModelError(f"anny topology {topology!r} is unknown; expected one of {', '.join(TOPOLOGIES)}")
    single = pose.ndim == 2
    pose = (pose[None] if single else pose).to(torch.float64).cpu()
    phenotype = check_phenotype(phenotype)
    model = make_anny_model(topology)
    perm = smpl_permutation(list(model.bone_labels), list(model.bone_parents))
    with torch.no_grad():
        rest = model(phenotype_kwargs=dict(phenotype))
        deltas = fite_pose_to_anny(pose, perm, rest["rest_bone_heads"][0, perm[0]])
        out = model(pose_parameters=deltas, phenotype_kwargs=dict(phenotype), pose_parameterization="local-ref")
    v = out["vertices"].to(torch.float64) @ torch.from_numpy(AXIS_CHANGE).T  # (B, V, 3)
    return v[0] if single else v
