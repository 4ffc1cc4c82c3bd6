"""Importers (CAPE, ReSynth, plain scan folders) on small files written here in each source format.

No SMPL file is used: synthetic SMPL-like (24 joints) and SMPL-X-like (55 joints) model files with
closed meshes (spheres and tubes per bone) stand in, built from a known skeleton. Frames are made
from known poses with fite's own LBS, so importing must give those poses back.
"""

from __future__ import annotations

import argparse
import json
import pickle

import numpy as np
import pytest
import torch
import trimesh

from fite.body import SMPL_PARENTS, body_from_smpl, read_smpl_model
from fite.data import Subject, read_frame
from fite.data.importers import (
    SourceFrame,
    assign_splits,
    commands,
    fit_poses,
    parse_split,
)
from fite.errors import ConfigError, DataError, FiteError, MeshError
from fite.testing import SMPL_LIKE_JOINTS, _soft_bone_weights

EXACT = 1e-6  # poses copied from source files: float64 round trip, no arithmetic
FIT_MEAN_MM = 2.0  # the synthetic targets are pure LBS, so a converged fit is ~0 mm


# --------------------------------------------------------------------------- synthetic models
def _skeleton(kind: str) -> tuple[np.ndarray, list[int]]:
    joints, parents = [tuple(j) for j in SMPL_LIKE_JOINTS], list(SMPL_PARENTS)
    if kind == "smpl":
        return np.array(joints), parents
    joints, parents = joints[:22], parents[:22]
    head = SMPL_LIKE_JOINTS[15]
    for off in ((0, -0.04, 0.05), (0.03, 0.05, 0.07), (-0.03, 0.05, 0.07)):  # jaw, eyes
        joints.append(tuple(head + off))
        parents.append(15)
    for wrist, sgn in ((20, 1), (21, -1)):  # 5 fingers x 3 joints per hand
        for k in range(5):
            prev = wrist
            for s in range(3):
                joints.append(tuple(SMPL_LIKE_JOINTS[wrist] + (sgn * (0.05 + 0.03 * s), 0, 0.02 * (k - 2))))
                parents.append(prev)
                prev = len(joints) - 1
    return np.array(joints), parents


def _model_arrays(kind: str) -> dict:
    J, par = _skeleton(kind)
    parts = []
    for j, p in enumerate(par):
        r = 0.03 if j < 22 else 0.012
        parts.append(trimesh.creation.icosphere(subdivisions=1, radius=r).apply_translation(J[j]))
        if p >= 0 and np.linalg.norm(J[j] - J[p]) > 0.05:
            parts.append(trimesh.creation.cylinder(radius=0.025, segment=np.stack([J[p], J[j]]), sections=8))
    mesh = trimesh.util.concatenate(parts)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    w = _soft_bone_weights(v, J, par, sigma=0.05 if kind == "smpl" else 0.02)
    w[w < 1e-4] = 0
    w /= w.sum(1, keepdims=True)
    e = np.eye(3)
    basis = [v * e[i] for i in range(3)] + [np.sin(3 * v[:, [1]]) * e[i] for i in range(3)] + [
        np.cos(2 * v[:, [0]]) * e[i] for i in range(3)] + [v[:, [0]] * v[:, [1]] * e[2]]
    d = ((v[None] - J[:, None]) ** 2).sum(-1)
    reg = np.zeros((len(J), len(v)))
    for j in range(len(J)):
        reg[j, np.argsort(d[j])[:8]] = 1 / 8
    return {"v_template": v, "shapedirs": np.stack(basis, -1) * 0.05,
            "posedirs": np.zeros((len(v), 3, 9 * (len(J) - 1))), "J_regressor": reg, "weights": w,
            "kintree_table": np.array([[4294967295] + par[1:], list(range(len(J)))], dtype=np.int64),
            "f": f.astype(np.uint32)}


@pytest.fixture(scope="module")
def smpl_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("models") / "SMPL_MALE.npz"
    np.savez(path, **_model_arrays("smpl"))
    return path


@pytest.fixture(scope="module")
def smplx_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("models") / "SMPLX_FEMALE.npz"
    np.savez(path, **_model_arrays("smplx"))
    return path


def _poses(rng, B: int, J: int, scale: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    pose = rng.uniform(-scale, scale, size=(B, J, 3))
    return pose, rng.normal(size=(B, 3)) * 0.5


def _import(argv: list[str]) -> int:
    """``fite import ...`` through the CLI when it is registered, else through commands directly."""
    from fite import cli

    if "import" in cli.COMMANDS:
        return cli.main(["import", *argv, "--no-progress"])
    parser = argparse.ArgumentParser()
    commands.add_arguments(parser)
    try:
        return commands.run(parser.parse_args([*argv, "--no-progress"]))
    except FiteError as e:
        import sys

        print(f"fite: error: {e}", file=sys.stderr)
        return 2


def _error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("fite: error: "), err
    return err[-1]


def _check_ok(root, needs: str = "all"):
    from fite.data.check import check_subject

    report = check_subject(root, needs=needs)
    assert report.ok, [str(p) for p in report.problems]


# --------------------------------------------------------------------------- CAPE
def _write_cape(root, model_path, rng):
    model = read_smpl_model(model_path)
    minimal = model.v_template * 1.02 + rng.normal(size=model.v_template.shape) * 1e-3
    (root / "minimal_body_shape" / "00096").mkdir(parents=True)
    np.save(root / "minimal_body_shape" / "00096" / "00096_minimal.npy", minimal)
    body = body_from_smpl(model, tpose_vertices=minimal)
    truth = {}
    for seq, n in (("longshort_ATUsquat", 3), ("longshort_hips", 2), ("shortlong_ATUsquat", 1)):
        (root / "sequences" / "00096" / seq).mkdir(parents=True)
        pose, transl = _poses(rng, n, 24)
        v = body.posed_vertices(torch.from_numpy(pose), torch.from_numpy(transl)).numpy()
        for i in range(n):
            name = f"{seq}.{i + 1:06d}"
            np.savez(root / "sequences" / "00096" / seq / f"{name}.npz", v_posed=v[i],
                     pose=pose[i].reshape(72), transl=transl[i])
            truth[name] = (pose[i], transl[i], v[i])
    return truth, model


def test_cape_import(tmp_path, smpl_file, rng, capsys):
    truth, model = _write_cape(tmp_path / "cape", smpl_file, rng)
    out = tmp_path / "data" / "00096_longshort"
    rc = _import(["cape", str(tmp_path / "cape"), "--subject", "00096", "--outfit", "longshort",
                  "--smpl-model", str(smpl_file), "--out", str(out), "--num-points", "500",
                  "--test-every", "2"])
    assert rc == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert "frames   train 3, test 2" in text and "points   500 per frame" in text
    sub = Subject(out)
    names = {s: [p.stem for p in sub.frame_paths(s)] for s in ("train", "test")}
    assert names["test"] == ["longshort_ATUsquat.000002", "longshort_hips.000001"]
    for split, ns in names.items():
        for name in ns:
            fr = sub.read(split, name, needs=("pose", "transl", "scan_v", "scan_f", "scan_pc", "scan_n"))
            pose, transl, v = truth[name]
            assert fr.pose.shape == (24, 3) and fr.scan_pc.shape == (500, 3)
            np.testing.assert_allclose(fr.pose, pose, atol=EXACT)
            np.testing.assert_allclose(fr.transl, transl, atol=EXACT)
            np.testing.assert_allclose(fr.scan_v, v, atol=EXACT)
            np.testing.assert_array_equal(fr.scan_f, model.faces)
    info = sub.info
    assert info["complete"] and info["gender"] == "male" and info["source"]["importer"] == "cape"
    assert max(r["body_to_scan_mm"] for r in info["frames"].values()) < 1.0
    assert sub.body.hash == info["body_hash"]
    _check_ok(out)


def test_cape_motions_gender_and_errors(tmp_path, smpl_file, rng, capsys):
    _write_cape(tmp_path / "cape", smpl_file, rng)
    base = ["cape", str(tmp_path / "cape"), "--subject", "00096", "--smpl-model", str(smpl_file),
            "--num-points", "200"]
    out = tmp_path / "a"
    assert _import(base + ["--outfit", "longshort", "--motions", "hip*", "--out", str(out)]) == 0
    assert [p.stem for p in Subject(out).frame_paths("train")] == ["longshort_hips.000001",
                                                                   "longshort_hips.000002"]
    assert _import(base + ["--outfit", "longshort", "--gender", "female", "--out", str(tmp_path / "b")]) == 2
    assert "model file is for gender 'male'" in _error(capsys)
    assert _import(base + ["--outfit", "blazer", "--out", str(tmp_path / "c")]) == 2
    assert "outfits found: longshort, shortlong" in _error(capsys)
    assert _import(base + ["--outfit", "longshort", "--motions", "hip*", "--out", str(out)]) == 2
    assert "--resume" in _error(capsys)


# --------------------------------------------------------------------------- ReSynth
def _write_resynth(root, model_path, rng, B=4, params=None):
    model = read_smpl_model(model_path)
    betas = rng.normal(size=10) * 0.5
    body = body_from_smpl(model, betas=betas)
    pose, transl = _poses(rng, B, 55, scale=0.4)
    pose[:, 0] *= 3  # any root orientation
    verts = body.posed_vertices(torch.from_numpy(pose), torch.from_numpy(transl)).numpy()
    names = []
    for i in range(B):
        split = "test" if i == B - 1 else "train"
        (root / split).mkdir(parents=True, exist_ok=True)
        v, f = verts[i], model.faces
        tri = v[f]
        n_f = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area = np.linalg.norm(n_f, axis=1)
        fid = rng.choice(len(f), 3000, p=area / area.sum())
        bary = rng.dirichlet(np.ones(3), 3000)
        pc = (tri[fid] * bary[:, :, None]).sum(1)
        name = f"rp_test_posed_001.{i:05d}"
        names.append(name)
        np.savez(root / split / f"{name}.npz", scan_pc=pc.astype(np.float32),
                 scan_n=(n_f[fid] / area[fid, None]).astype(np.float32), body_verts=v.astype(np.float32),
                 scan_name=np.array(name), posmap256=np.zeros((8, 8, 3)), vtransf=np.zeros((4, 3, 3)))
        if params is not None:
            rec = {"global_orient": pose[i, 0], "body_pose": pose[i, 1:22].reshape(63),
                   "jaw_pose": pose[i, 22], "leye_pose": pose[i, 23], "reye_pose": pose[i, 24],
                   "left_hand_pose": pose[i, 25:40].reshape(45), "right_hand_pose": pose[i, 40:55],
                   "transl": transl[i], "betas": betas}
            params.mkdir(exist_ok=True)
            if i % 2:
                (params / f"{name}.pkl").write_bytes(pickle.dumps(rec, protocol=2))
            else:
                np.savez(params / f"{name}.npz", **rec)
    return dict(zip(names, zip(pose, transl, strict=True), strict=True)), betas


def _resynth_frames(out):
    sub = Subject(out)
    return {p.stem: (s, read_frame(p, needs=("pose", "transl"))) for s in ("train", "test")
            for p in sub.frame_paths(s)}


def test_resynth_with_params(tmp_path, smplx_file, rng, capsys):
    truth, betas = _write_resynth(tmp_path / "src", smplx_file, rng, params=tmp_path / "params")
    out = tmp_path / "rp"
    rc = _import(["resynth", str(tmp_path / "src"), "--smplx-model", str(smplx_file), "--params",
                  str(tmp_path / "params"), "--out", str(out), "--num-points", "2000",
                  "--poisson-depth", "6"])
    assert rc == 0, capsys.readouterr().err
    frames = _resynth_frames(out)
    assert sorted(frames) == sorted(truth) and frames["rp_test_posed_001.00003"][0] == "test"
    for name, (_, fr) in frames.items():
        np.testing.assert_allclose(fr.pose, truth[name][0], atol=EXACT)
        np.testing.assert_allclose(fr.transl, truth[name][1], atol=EXACT)
    info = Subject(out).info
    assert info["fit"]["max_mm"] < 1e-3  # float32 body_verts, exact parameters
    np.testing.assert_allclose(info["fit"]["betas"], betas, atol=EXACT)
    _check_ok(out)


@pytest.mark.slow
def test_resynth_fitted(tmp_path, smplx_file, rng, capsys):
    # One thread: after another test has set torch's thread count to 1 and back, the fit's small
    # batched solves ran > 4 min instead of 16-22 s (OpenMP threads spinning on 2 cores).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _resynth_fitted(tmp_path, smplx_file, rng, capsys)
    finally:
        torch.set_num_threads(threads)


def _resynth_fitted(tmp_path, smplx_file, rng, capsys):
    truth, _ = _write_resynth(tmp_path / "src", smplx_file, rng, B=3)
    out = tmp_path / "rp"
    rc = _import(["resynth", str(tmp_path / "src"), "--smplx-model", str(smplx_file), "--out",
                  str(out), "--num-points", "2000", "--poisson-depth", "6", "--split", "train"])
    assert rc == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert "fit      fitted to body_verts" in text
    info = Subject(out).info
    print("fit error (mm):", info["fit"]["mean_mm"], info["fit"]["max_mm"])
    assert info["fit"]["mean_mm"] < FIT_MEAN_MM
    frames = _resynth_frames(out)
    assert all(s == "train" for s, _ in frames.values())
    for name, (_, fr) in frames.items():
        np.testing.assert_allclose(fr.pose, truth[name][0], atol=1e-3)  # same rotations, ~exact fit
    _check_ok(out)


def test_fit_body_joints_only(smplx_file, rng):
    from fite.data.importers import FitSettings

    model = read_smpl_model(smplx_file)
    body = body_from_smpl(model, betas=np.zeros(10))
    pose, transl = _poses(rng, 2, 55)
    pose[:, 22:] = 0
    v = body.posed_vertices(torch.from_numpy(pose), torch.from_numpy(transl)).numpy()
    fit = fit_poses(model, v, FitSettings(joints="body"))
    assert fit.pose.shape == (2, 55, 3) and np.all(fit.pose[:, 22:] == 0)
    assert fit.rms_mm.max() < 0.1


# --------------------------------------------------------------------------- plain scans
@pytest.fixture
def scan_folder(tmp_path, smpl_like, rng):
    src = tmp_path / "scans"
    src.mkdir()
    pose, transl = _poses(rng, 3, 24, scale=0.3)
    v = smpl_like.posed_vertices(torch.from_numpy(pose), torch.from_numpy(transl)).numpy()
    f = smpl_like.faces.numpy()
    for i, (ext, pext) in enumerate((("ply", "npz"), ("obj", "json"), ("ply", "json"))):
        trimesh.Trimesh(v[i], f, process=False).export(src / f"frame{i}.{ext}")
        if pext == "npz":
            np.savez(src / f"frame{i}.npz", pose=pose[i].reshape(-1), transl=transl[i])
        else:
            (src / f"frame{i}.json").write_text(json.dumps({"pose": pose[i].tolist(), "transl": transl[i].tolist()}))
    body = tmp_path / "body.npz"
    smpl_like.save(body)
    return src, body, pose, transl


def test_scans_import(tmp_path, scan_folder, capsys):
    src, body, pose, transl = scan_folder
    out = tmp_path / "s"
    rc = _import(["scans", str(src), "--body", str(body), "--out", str(out), "--num-points", "300",
                  "--split", "test=frame1"])
    assert rc == 0, capsys.readouterr().err
    sub = Subject(out)
    assert [p.stem for p in sub.frame_paths("test")] == ["frame1"]
    for i in range(3):
        fr = sub.read("test" if i == 1 else "train", f"frame{i}", needs=("pose", "transl", "scan_v"))
        np.testing.assert_allclose(fr.pose, pose[i], atol=EXACT)
        np.testing.assert_allclose(fr.transl, transl[i], atol=EXACT)
    _check_ok(out)


def test_scans_overwrite_keeps_the_users_files(tmp_path, scan_folder, capsys):
    src, body, _, _ = scan_folder
    out = tmp_path / "s"
    argv = ["scans", str(src), "--body", str(body), "--out", str(out), "--num-points", "300"]
    assert _import(argv) == 0
    (out / "train" / "mine.npz").write_bytes(b"user")
    (out / "train" / "readme.txt").write_text("user")
    assert _import(argv + ["--overwrite"]) == 0, capsys.readouterr().err
    assert (out / "train" / "mine.npz").read_bytes() == b"user"
    assert (out / "train" / "readme.txt").read_text() == "user"
    assert sorted(p.stem for p in Subject(out).frame_paths("train")) == ["frame0", "frame1", "frame2", "mine"]
    foreign = tmp_path / "foreign"
    (foreign / "train").mkdir(parents=True)
    (foreign / "train" / "mine.npz").write_bytes(b"user")
    capsys.readouterr()
    assert _import(["scans", str(src), "--body", str(body), "--out", str(foreign), "--num-points", "300",
                    "--overwrite"]) == 2
    assert "fite did not write" in _error(capsys)
    assert (foreign / "train" / "mine.npz").read_bytes() == b"user"


def test_scans_open_mesh_and_close(tmp_path, scan_folder, capsys):
    src, body, _, _ = scan_folder
    m = trimesh.load(src / "frame0.ply", process=False)
    trimesh.Trimesh(m.vertices, np.asarray(m.faces)[1:], process=False).export(src / "frame0.ply")
    argv = ["scans", str(src), "--body", str(body), "--num-points", "300", "--frames", "1"]
    assert _import(argv + ["--out", str(tmp_path / "a")]) == 2
    msg = _error(capsys)
    assert "frame0.ply" in msg and "open (3 boundary edges)" in msg and "--close" in msg
    assert _import(argv + ["--out", str(tmp_path / "b"), "--close", "--poisson-depth", "6"]) == 0
    assert Subject(tmp_path / "b").info["frames"]["frame0"]["closed_by_poisson"] is True
    _check_ok(tmp_path / "b", needs="template")


def test_scans_joint_mismatch_and_failed_frame(tmp_path, scan_folder, tiny, capsys):
    src, body, _, _ = scan_folder
    tiny_path = tmp_path / "tiny.npz"
    tiny.save(tiny_path)
    assert _import(["scans", str(src), "--body", str(tiny_path), "--out", str(tmp_path / "a")]) == 2
    assert "has 24 joints; expected 6 (the body's joint count" in _error(capsys)
    (src / "frame2.json").write_text("{not json")
    out = tmp_path / "b"
    argv = ["scans", str(src), "--body", str(body), "--out", str(out), "--num-points", "100"]
    assert _import(argv) == 2
    assert "frame2.json: not valid JSON" in _error(capsys)
    assert [p.stem for p in Subject(out).frame_paths("train")] == ["frame0", "frame1"]
    info = Subject(out).info
    assert info["complete"] is False and "frame2.json" in info["error"]
    assert set(info["frames"]) == {"frame0", "frame1"} and "frame2" not in info["frames"]
    (src / "frame2.json").unlink()
    (src / "frame2.npz").write_bytes((src / "frame0.npz").read_bytes())
    assert _import(argv + ["--resume"]) == 0
    assert "(2 kept from an earlier run)" in capsys.readouterr().out
    resumed = Subject(out).info
    assert resumed["complete"] is True and "resume" not in resumed["settings"]
    for name in ("frame0", "frame1"):  # the kept frames keep their facts from the first run
        assert resumed["frames"][name] == info["frames"][name] and "body_to_scan_mm" in resumed["frames"][name]


def test_scans_missing_pose_file(tmp_path, scan_folder, capsys):
    src, body, _, _ = scan_folder
    (src / "frame0.npz").unlink()
    with pytest.raises(DataError, match=r"frame0\.ply: no pose file; expected frame0\.npz or frame0\.json"):
        from fite.data.importers import list_scan_frames

        list_scan_frames(src)


# --------------------------------------------------------------------------- splits
def test_split_specs(tmp_path):
    frames = [SourceFrame(f"f{i}", tmp_path / f"f{i}", "test" if i == 0 else None) for i in range(6)]
    assert assign_splits(frames, parse_split(None)) == ["train"] * 6
    assert assign_splits(frames, parse_split(None, test_every=3)).count("test") == 2
    assert assign_splits(frames, parse_split("0.34")) == ["train"] * 4 + ["test"] * 2
    assert assign_splits(frames, parse_split("source"))[:2] == ["test", "train"]
    (tmp_path / "t.txt").write_text("f1\n# comment\nf2\n")
    assert assign_splits(frames, parse_split("test=@" + str(tmp_path / "t.txt") + ";train=f4,f5")) == [
        None, "test", "test", None, "train", "train"]
    assert assign_splits(frames, parse_split("test=f[01]")) == ["test", "test"] + ["train"] * 4
    with pytest.raises(ConfigError, match="match\\(es\\) no frame"):
        assign_splits(frames, parse_split("test=nope"))
    for bad in ("1.5", "train=f1", "foo", "test="):
        with pytest.raises(ConfigError):
            parse_split(bad)


def test_poisson_error_is_a_mesh_error():
    from fite.data.importers._mesh import poisson_points

    with pytest.raises(MeshError):
        poisson_points(np.zeros((3, 3)), np.ones((3, 3)), depth=5, where="x")

