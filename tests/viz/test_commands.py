"""`fite render` end to end on tmp_path: body sheets, motion sheets and GIFs, meshes and point clouds."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from fite.cli import _common_parser
from fite.errors import ConfigError, DataError, FiteError, MeshError
from fite.motion.sequence import MotionSequence
from fite.testing import random_pose, smpl_like_body, tiny_body
from fite.viz import commands
from fite.viz.commands import parse_frames
from fite.viz.image import LABEL_PX

SIZE = 48


def _run(argv: list[str]) -> int:
    p = argparse.ArgumentParser(parents=[_common_parser()])
    commands.add_arguments(p)
    return commands.run(p.parse_args(argv + ["--no-progress", "--size", str(SIZE), "--supersample", "1"]))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("render")
    body = smpl_like_body()
    body.save(d / "body.npz")
    T = 7
    poses = random_pose(body.num_joints, batch=T, scale=0.5, rng=np.random.default_rng(3))
    transl = torch.zeros(T, 3, dtype=torch.float64)
    transl[:, 0] = torch.linspace(0, 0.5, T)
    MotionSequence(poses, transl, 30.0, body.joint_names, body.hash, "test").save(d / "motion.npz")
    other = tiny_body()
    MotionSequence(torch.zeros(2, other.num_joints, 3, dtype=torch.float64),
                   torch.zeros(2, 3, dtype=torch.float64), 30.0, other.joint_names, other.hash
                   ).save(d / "other_motion.npz")
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    sphere.export(d / "sphere.ply")
    trimesh.creation.box(extents=(0.2, 0.5, 0.1)).export(d / "box.obj")
    pts = np.asarray(sphere.vertices)
    rows = "\n".join(" ".join(f"{x:.6f}" for x in r) for r in np.concatenate([pts, pts / 0.3], 1))
    (d / "points.ply").write_text(
        f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\n"
        + "".join(f"property float {c}\n" for c in ("x", "y", "z", "nx", "ny", "nz"))
        + "end_header\n" + rows + "\n")
    (d / "broken.ply").write_text("ply\nthis is not a mesh\n")
    return d


def _png(path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def test_body_sheet(files, tmp_path):
    out = tmp_path / "sheet.png"
    assert _run([str(files / "body.npz"), "--views", "front,side", "--out", str(out)]) == 0
    img = _png(out)
    # smpl_like rests in a T-pose: tiles are rest and canonical; two rows (views).
    assert img.shape[1] == 4 + 2 * (SIZE + 4)
    assert img.shape[0] > 2 * (SIZE + LABEL_PX)
    assert (img < 200).any(axis=-1).mean() > 0.02  # a body is drawn


def test_motion_sheet_and_gif(files, tmp_path):
    out, gif = tmp_path / "m.png", tmp_path / "m.gif"
    rc = _run([str(files / "body.npz"), "--motion", str(files / "motion.npz"), "--frames", "0:7:2",
               "--views", "front,back,three_quarter", "--out", str(out), "--gif", str(gif)])
    assert rc == 0
    img = _png(out)
    assert img.shape[1] == 4 + 4 * (SIZE + 4)  # frames 0, 2, 4, 6
    with Image.open(gif) as g:
        assert g.n_frames == 4 and g.size[0] == 4 + 3 * (SIZE + 4)
        assert g.info["duration"] == 70  # 30 fps / step 2 = 15 fps → 66.7 ms, stored in 10 ms steps


def test_meshes_and_points_side_by_side(files, tmp_path):
    out, gif = tmp_path / "x.png", tmp_path / "turn.gif"
    names = ["sphere.ply", "box.obj", "points.ply", "body.npz"]
    assert _run([str(files / n) for n in names] + ["--out", str(out), "--gif", str(gif)]) == 0
    img = _png(out)
    assert img.shape[1] == 4 + 4 * (SIZE + 4)
    assert _run([str(files / n) for n in names] + ["--out", str(out), "--own-framing"]) == 0
    assert _png(out).shape == img.shape
    with Image.open(gif) as g:
        assert g.n_frames == commands.TURNTABLE_STEPS
    item = commands.load_item(files / "points.ply")
    assert item.faces is None and item.normals is not None
    np.testing.assert_allclose(np.linalg.norm(item.normals, axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize(("argv", "error", "match"), [
    (["missing.npz"], DataError, "file not found"),
    (["broken.ply"], MeshError, "broken.ply"),
    (["body.npz", "--motion", "other_motion.npz"], DataError, "made for body"),
    (["body.npz", "--motion", "motion.npz", "--frames", "0:20"], ConfigError, "--frames"),
    (["body.npz", "--motion", "motion.npz", "--frames", "9"], ConfigError, r"\[0, 7\)"),
    (["body.npz", "--views", "sideways"], ConfigError, "sideways"),
    (["sphere.ply", "--motion", "motion.npz"], ConfigError, "--motion"),
])
def test_user_errors(files, tmp_path, argv, error, match):
    argv = [str(files / a) if a.endswith((".npz", ".ply")) else a for a in argv]
    with pytest.raises(error, match=match):
        _run(argv + ["--out", str(tmp_path / "x.png")])
    assert not (tmp_path / "x.png").exists()


def test_parse_frames():
    np.testing.assert_array_equal(parse_frames("0:100:10", 100), np.arange(0, 100, 10))
    np.testing.assert_array_equal(parse_frames("::3", 7), [0, 3, 6])
    np.testing.assert_array_equal(parse_frames("4, 1", 7), [4, 1])
    np.testing.assert_array_equal(parse_frames(None, 3), [0, 1, 2])
    assert len(parse_frames(None, 1000)) == commands.DEFAULT_SHEET_FRAMES
    for bad in ("a:b", "0:101", "-1", "5:5", "1:2:3:4", "0:10:0"):
        with pytest.raises(ConfigError):
            parse_frames(bad, 100)


def test_cli_main(files, tmp_path):
    from fite import cli

    try:
        cli.build_parser()
    except (ImportError, SyntaxError) as e:  # other subcommands are written in parallel
        pytest.skip(f"another `fite` subcommand is not importable yet ({e})")
    out = tmp_path / "cli.png"
    assert cli.main(["render", str(files / "body.npz"), "--out", str(out), "--size", "32",
                     "--no-progress"]) == 0
    assert out.is_file()
    assert cli.main(["render", str(tmp_path / "nope.ply"), "--out", str(out)]) == 2
    assert issubclass(MeshError, FiteError)


def test_load_item_reads_the_normals_of_a_binary_ply(tmp_path, rng):
    """A binary PLY point cloud (what fite animate writes): trimesh holds its properties as a structured
    array, and the normals come back equal to those written."""
    from fite.avatar.io import read_points_ply, write_points_ply

    x = rng.normal(size=(50, 3)).astype(np.float32)
    n = rng.normal(size=(50, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    write_points_ply(tmp_path / "p.ply", x, n)
    assert read_points_ply(tmp_path / "p.ply")[0].shape == (50, 3)
    item = commands.load_item(tmp_path / "p.ply")
    assert item.faces is None
    np.testing.assert_allclose(item.normals, n, atol=1e-6)
    np.testing.assert_allclose(item.vertices, x, atol=1e-6)
