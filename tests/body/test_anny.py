"""The embedded Anny body: surface, frame, skeleton, weights, T-pose, equality with anny's own forward pass,
the MakeHuman topology and its index map, file round trips, the cache and the ``fite body`` command."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from fite.body import SMPL_JOINT_NAMES, SMPL_PARENTS, SkinnedBody
from fite.body.anny import AnnyBuild, anny_forward_vertices, build_anny
from fite.body.anny_rig import BONES_TO_REMOVE, SMPL_FROM_MB, check_phenotype, derive_tpose
from fite.errors import BodyModelError, FiteError
from fite.testing import random_pose

ATOL_SAME = 1e-9  # float64, the same products in a different order (anny's FK vs ours)
ATOL_REST = 1e-6  # bound for rest positions under the axis change
TPOSE_DEG = 5.0  # bound for T-pose bone directions


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True)


def _angle_deg(a: torch.Tensor, b) -> float:
    b = torch.as_tensor(b, dtype=a.dtype)
    return math.degrees(float(torch.arccos((_unit(a) * _unit(b)).sum().clamp(-1, 1))))


# ---------------------------------------------------------------- surface, skeleton, weights
def test_body_surface_is_one_closed_outward_component(anny_body):
    b = anny_body
    assert b.vertices.dtype == torch.float64 and b.faces.dtype == torch.int64
    mesh = trimesh.Trimesh(b.vertices.numpy(), b.faces.numpy(), process=False)
    assert mesh.is_watertight
    assert len(mesh.split(only_watertight=False)) == 1
    assert mesh.volume > 0.03  # outward faces (positive volume); an adult is 0.04–0.12 m³
    height = float(b.vertices[:, 1].max() - b.vertices[:, 1].min())
    assert 1.4 < height < 2.0, height  # metres


def test_skeleton_is_smpl(anny_body):
    b = anny_body
    assert b.num_joints == 24
    assert b.joint_names == SMPL_JOINT_NAMES
    assert tuple(b.parents.tolist()) == SMPL_PARENTS
    assert len(SMPL_FROM_MB) == 24 and not set(BONES_TO_REMOVE) & set(SMPL_FROM_MB)


def test_weights_dense_rows_sum_to_one(anny_body):
    w = anny_body.weights
    assert w.shape == (anny_body.num_vertices, 24) and w.dtype == torch.float64
    assert float(w.min()) >= 0
    assert float((w.sum(1) - 1).abs().max()) < 1e-12
    assert bool((w.max(0).values > 0.3).all())  # every joint drives some vertex (collars least)


def _raw_merged_weights(num_vertices: int) -> np.ndarray:
    """hm08 weights straight from anny's weights.cmu_mb.json, removed bones merged by hand (the reference)."""
    anny = pytest.importorskip("anny")
    path = Path(anny.__file__).parent / "data/mpfb2/rigs/standard/weights.cmu_mb.json"
    raw = json.loads(path.read_text())["weights"]
    merge = {"LHipJoint": "Hips", "RHipJoint": "Hips", "LThumb": "LeftHand", "RThumb": "RightHand",
             "LeftHandFinger1": "LeftFingerBase", "RightHandFinger1": "RightFingerBase", "Neck1": "Neck"}
    W = np.zeros((num_vertices, 24))
    for bone, pairs in raw.items():
        j = SMPL_FROM_MB.index(merge.get(bone, bone))
        for v, w in pairs:
            W[v, j] += w
    return W / W.sum(1, keepdims=True)


def test_removed_bones_merge_into_kept_ancestors(anny_build):
    """LThumb's weight goes to the wrist, LeftHandFinger1's to the hand, Neck1's to the neck, ..."""
    W = _raw_merged_weights(anny_build.makehuman.num_vertices)
    ours = anny_build.body.weights.numpy()
    ref = W[anny_build.body_to_makehuman.numpy()]
    assert np.abs(ours - ref).max() < 1e-9
    assert np.abs(anny_build.makehuman.weights.numpy() - W).max() < 1e-9


# ---------------------------------------------------------------- frame
def test_frame_front_is_z_left_is_x(anny_body):
    b, v, w = anny_body, anny_body.vertices, anny_body.weights
    jz = lambda name: b.joints[b.joint_index(name)]  # noqa: E731
    head = jz("head")
    above = v[:, 1] > head[1]
    nose = v[above][v[above][:, 2].argmax()]
    assert nose[2] > head[2] + 0.05 and abs(float(nose[0])) < 0.01  # nose tip: front, on the midline
    for side, sx in (("left", 1.0), ("right", -1.0)):
        toes = v[w[:, b.joint_index(f"{side}_foot")] > 0.5]
        assert float(toes[:, 2].min()) > float(jz(f"{side}_ankle")[2])  # toes in front of the ankle
        hand = v[w[:, b.joint_index(f"{side}_hand")] > 0.5]
        assert float((sx * hand[:, 0]).min()) > 0.3  # left hand at +X, right at −X
        assert sx * float(jz(f"{side}_wrist")[0]) > sx * float(jz(f"{side}_elbow")[0]) > 0
    assert float(jz("head")[1]) > float(jz("pelvis")[1]) > float(jz("left_ankle")[1])  # Y up


def test_rest_vertices_equal_anny_rest_under_axis_change(anny_build):
    zero = torch.zeros(1, 24, 3, dtype=torch.float64)
    for name, body in (("body", anny_build.body), ("makehuman", anny_build.makehuman)):
        ref = anny_forward_vertices(anny_build.phenotype, zero, topology=name)[0]
        assert ref.shape == body.vertices.shape
        assert float((ref - body.vertices).abs().max()) <= ATOL_REST


def test_axis_change_matches_makehuman_frame(anny_build):
    """Independent of anny's loader: anny's template, turned by AXIS_CHANGE, is MakeHuman's base.obj
    (decimetres, Y up, facing +Z) scaled to metres, vertex for vertex through the base-mesh index."""
    import anny

    from fite.body.anny_rig import AXIS_CHANGE, make_anny_model

    obj = Path(anny.__file__).parent / "data/mpfb2/3dobjs/base.obj"
    v_obj = np.array([[float(x) for x in line.split()[1:4]] for line in obj.read_text().splitlines()
                      if line.startswith("v ")])
    assert v_obj.shape == (19158, 3)
    model = make_anny_model("body")
    template = model.template_vertices.double().numpy() @ AXIS_CHANGE.T
    idx = anny_build.body_to_makehuman.numpy()
    assert np.abs(template - 0.1 * v_obj[idx]).max() < 1e-6


# ---------------------------------------------------------------- T-pose
def test_tpose_aligns_arms_with_x_and_legs_with_minus_y(anny_body):
    b = anny_body
    J = b.kinematics(b.tpose).joints[0]
    ix = b.joint_index
    for side, sx in (("left", 1.0), ("right", -1.0)):
        for a, c in (("shoulder", "elbow"), ("elbow", "wrist")):
            d = J[ix(f"{side}_{c}")] - J[ix(f"{side}_{a}")]
            assert _angle_deg(d, [sx, 0, 0]) < TPOSE_DEG
        for a, c in (("hip", "knee"), ("knee", "ankle")):
            d = J[ix(f"{side}_{c}")] - J[ix(f"{side}_{a}")]
            assert _angle_deg(d, [0, -1, 0]) < 0.5  # vertical thighs and shins
    # Only arm and leg joints move; the canonical pose spreads the thighs by 15° from vertical.
    moved = {n for n, t in zip(b.joint_names, b.tpose, strict=True) if float(t.norm()) > 0}
    assert moved <= {f"{s}_{j}" for s in ("left", "right") for j in ("shoulder", "elbow", "hip", "knee")}
    Jc = b.kinematics(b.canonical_pose(15.0)).joints[0]
    thigh = Jc[ix("left_knee")] - Jc[ix("left_hip")]
    assert abs(_angle_deg(thigh, [0, -1, 0]) - 15.0) < 0.1 and thigh[0] > 0


def test_derive_tpose_on_a_synthetic_skeleton(smpl_like):
    """Bone alignment is exact for any rest skeleton (no anny needed): tilt the arms and legs first."""
    rng = np.random.default_rng(3)
    joints = smpl_like.joints + torch.from_numpy(rng.normal(scale=0.03, size=(24, 3)))
    tpose = derive_tpose(joints, smpl_like.parents, smpl_like.joint_names)
    from fite.body import forward_kinematics

    J = forward_kinematics(tpose[None], joints, smpl_like.parents).joints[0]
    ix = smpl_like.joint_index
    for a, c, target in (("left_shoulder", "left_elbow", [1, 0, 0]), ("right_elbow", "right_wrist", [-1, 0, 0]),
                         ("left_hip", "left_knee", [0, -1, 0]), ("right_knee", "right_ankle", [0, -1, 0])):
        assert _angle_deg(J[ix(c)] - J[ix(a)], target) < 1e-5


# ---------------------------------------------------------------- our LBS == anny's forward
@pytest.mark.parametrize("topology", ["body", "makehuman"])
def test_lbs_equals_anny_forward_on_random_poses(anny_build, topology):
    body = anny_build.body if topology == "body" else anny_build.makehuman
    pose = random_pose(24, batch=4, scale=0.8, rng=np.random.default_rng(7))
    pose[0] = body.tpose  # the T-pose too
    ref = anny_forward_vertices(anny_build.phenotype, pose, topology=topology)
    ours = body.posed_vertices(pose)
    assert ours.shape == ref.shape == (4, body.num_vertices, 3) and ours.dtype == torch.float64
    err = float((ours - ref).abs().max())
    assert err <= ATOL_SAME, err
    assert float((ours[1:] - body.vertices).abs().max()) > 0.1  # the poses really move the body


# ---------------------------------------------------------------- makehuman topology
def test_makehuman_topology_shares_skeleton_and_positions(anny_build):
    mh, body, idx = anny_build.makehuman, anny_build.body, anny_build.body_to_makehuman
    assert mh.num_vertices == 19158
    assert mh.joint_names == body.joint_names and torch.equal(mh.parents, body.parents)
    assert torch.equal(mh.joints, body.joints) and torch.equal(mh.tpose, body.tpose)
    assert idx.shape == (body.num_vertices,) and idx.dtype == torch.int64
    assert len(torch.unique(idx)) == body.num_vertices  # injective
    assert float((mh.vertices[idx] - body.vertices).abs().max()) <= ATOL_REST
    assert float((mh.weights[idx] - body.weights).abs().max()) < 1e-12
    # hm08's helper-tights layer (vertices 15328–18001) is in makehuman but not in the body.
    assert not bool(((idx >= 15328) & (idx <= 18001)).any())
    assert float((mh.weights.sum(1) - 1).abs().max()) < 1e-12


def test_source_records_model_and_phenotype(anny_build):
    info = anny_build.body.source_info
    assert info["model"] == "anny" and info["rig"] == "cmu_mb" and info["topology"] == "anny-noeyes-notongue"
    assert info["anny_version"] and info["phenotype"] == anny_build.phenotype
    assert anny_build.phenotype["gender"] == 1.0 and abs(anny_build.phenotype["age"] - 2 / 3) < 1e-12
    assert anny_build.makehuman.source_info["topology"].startswith("makehuman")


# ---------------------------------------------------------------- files, cache, phenotypes
def test_build_save_load_round_trip(anny_build, tmp_path):
    anny_build.save(tmp_path)
    back = AnnyBuild.load(tmp_path)
    assert back.body.hash == anny_build.body.hash and back.makehuman.hash == anny_build.makehuman.hash
    assert torch.equal(back.body_to_makehuman, anny_build.body_to_makehuman)
    assert back.phenotype == anny_build.phenotype
    (tmp_path / "makehuman.npz").unlink()
    with pytest.raises(FiteError, match="makehuman.npz"):
        AnnyBuild.load(tmp_path)


def test_second_build_is_cached_and_fast(anny_build):
    t0 = time.perf_counter()
    again = build_anny()
    assert time.perf_counter() - t0 < 5.0
    assert again.body.hash == anny_build.body.hash


def test_phenotype_checks():
    with pytest.raises(BodyModelError, match="'age' is 2.0"):
        check_phenotype({"age": 2.0})
    with pytest.raises(BodyModelError, match="unknown name"):
        check_phenotype({"bmi": 0.5})
    with pytest.raises(BodyModelError, match="gender"):
        build_anny(gender=float("nan"))
    full = check_phenotype({})
    assert set(full) == {"gender", "age", "muscle", "weight", "height", "proportions", "cupsize", "firmness",
                         "african", "asian", "caucasian"}


# ---------------------------------------------------------------- the command
def test_cli_body_writes_default_body(anny_body, tmp_path, capsys):
    from fite.cli import main

    out = tmp_path / "a" / "body.npz"
    assert main(["body", "--out", str(out), "--no-progress"]) == 0
    loaded = SkinnedBody.load(out)
    assert loaded.hash == anny_body.hash
    assert anny_body.hash in capsys.readouterr().out


def test_cli_body_makehuman_and_errors(anny_build, tmp_path, capsys):
    from fite.cli import main

    assert main(["body", "--out", str(tmp_path / "body.npz"), "--makehuman", "--no-progress"]) == 0
    back = AnnyBuild.load(tmp_path)
    assert back.makehuman.hash == anny_build.makehuman.hash
    assert main(["body", "--out", str(tmp_path / "x.npz"), "--age", "3"]) == 2
    assert "age" in capsys.readouterr().err
    assert main(["body", "--out", str(tmp_path / "x.npz"), "--betas", "1,2"]) == 2


def _write_synthetic_smpl(path: Path, rng: np.random.Generator, V: int = 60) -> None:
    """A small SMPL-like npz (the keys of the real files, random values): only the CLI plumbing is tested."""
    w = rng.random((V, 24))
    reg = rng.random((24, V)) + 0.01
    np.savez(path, v_template=rng.normal(size=(V, 3)), shapedirs=rng.normal(size=(V, 3, 10)) * 0.01,
             posedirs=rng.normal(size=(V, 3, 207)) * 0.01, J_regressor=reg / reg.sum(1, keepdims=True),
             weights=w / w.sum(1, keepdims=True),
             kintree_table=np.array([[4294967295, *SMPL_PARENTS[1:]], list(range(24))], dtype=np.int64),
             f=rng.integers(0, V, size=(40, 3)).astype(np.uint32), J=rng.normal(size=(24, 3)))


def test_cli_body_smpl_files(tmp_path, rng):
    pytest.importorskip("fite.body.smpl")
    from fite.body.smpl import load_smpl_body
    from fite.cli import main

    model = tmp_path / "SMPL_NEUTRAL.npz"
    _write_synthetic_smpl(model, rng)
    tpose = rng.normal(size=(60, 3))
    np.save(tmp_path / "minimal_tpose.npy", tpose)
    out = tmp_path / "s" / "body.npz"
    assert main(["body", "--out", str(out), "--smpl", str(model), "--betas", "0.5,-0.2"]) == 0
    assert SkinnedBody.load(out).hash == load_smpl_body(model, betas=[0.5, -0.2]).hash
    assert main(["body", "--out", str(out), "--smpl", str(model), "--tpose-mesh",
                 str(tmp_path / "minimal_tpose.npy")]) == 0
    assert SkinnedBody.load(out).hash == load_smpl_body(model, tpose_vertices=tpose).hash
    assert main(["body", "--out", str(out), "--smpl", str(model), "--makehuman"]) == 2
    assert main(["body", "--out", str(out), "--smpl", str(model), "--tpose-mesh", str(tmp_path / "no.ply")]) == 2
