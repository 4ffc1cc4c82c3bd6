"""``fite animate --format ply|npz --meshes ply|obj|glb``: one npz of the sequence equal to the per-frame
PLYs and to ``predict``, meshes in every format with the same vertices, bad values one line with exit 2."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fite import cli, testing
from fite.avatar import io


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory, avatar_body):
    """A tiny run of one subject ``a`` (4 steps; 2 test frames)."""
    from fite import runtime

    root = tmp_path_factory.mktemp("exports")
    subject = testing.write_point_subject(root / "data" / "a", avatar_body, num_train=4, num_test=2, seed=1,
                                          offset=0.01)
    n = torch.get_num_threads()
    runtime.set_threads(1)
    try:
        assert cli.main(["train", str(root / "run"), "--subjects", str(subject), "--config",
                         testing.config_file("avatar"), "--stand-in", "--no-progress", "--epochs", "2"]) == 0
    finally:
        torch.set_num_threads(n)
    return root / "run"


def _animate(run, out, *argv) -> int:
    return cli.main(["animate", str(run), "--subject", "a", "--out", str(out), "--no-progress", "--no-gif", *argv])


def test_npz_holds_the_sequence_equal_to_the_plys_and_predict(trained_run, tmp_path):
    from fite.avatar.animate import predict
    from fite.avatar.run import RunFolder, find_subject, load_run, test_motion

    out = tmp_path / "both"
    assert _animate(trained_run, out, "--format", "ply,npz") == 0
    with np.load(out / "animation.npz", allow_pickle=False) as z:
        got = {k: z[k] for k in z.files}
    assert set(got) == {"points", "normals", "poses", "transl", "fps", "frames", "subject"}
    F, N = 2, testing.avatar_config().num_points
    assert got["points"].shape == got["normals"].shape == (F, N, 3)
    assert got["points"].dtype == got["normals"].dtype == np.float32
    assert got["frames"].tolist() == [0, 1] and float(got["fps"]) == 10.0 and str(got["subject"]) == "a"
    for t in range(F):
        x, n = io.read_points_ply(out / f"frame-{t:05d}.ply")
        np.testing.assert_array_equal(got["points"][t], x)
        np.testing.assert_array_equal(got["normals"][t], n)
    cfg, extra, model, feats, datas = load_run(trained_run)
    sd, g, subj = find_subject(RunFolder(trained_run), "a", extra, datas, feats, cfg, model)
    poses, transl, _ = test_motion(subj)
    np.testing.assert_array_equal(got["poses"], poses.numpy())
    np.testing.assert_array_equal(got["transl"], transl.numpy())
    pred = predict(model, g, sd, poses, transl)
    np.testing.assert_array_equal(got["points"], pred.x.numpy())
    np.testing.assert_array_equal(got["normals"], pred.n.numpy())

    only = tmp_path / "npz"  # npz alone: no PLY per frame; --frames records which frames of the motion
    assert _animate(trained_run, only, "--format", "npz", "--frames", "1") == 0
    assert not list(only.glob("frame-*.ply"))
    with np.load(only / "animation.npz", allow_pickle=False) as z:
        assert z["points"].shape == (1, N, 3) and z["frames"].tolist() == [0]
        np.testing.assert_allclose(z["points"][0], got["points"][0], atol=1e-6)  # a batch of 1, not 2: ulps


def test_meshes_in_every_format_have_the_same_vertices(trained_run, tmp_path):
    import trimesh

    out = tmp_path / "meshes"
    # the template's normals: the 4-step normal head's do not give a closed Poisson surface
    assert _animate(trained_run, out, "--frames", "1", "--meshes", "ply,obj,glb", "--set",
                    "output_normals=template") == 0
    meshes = {ext: trimesh.load(out / f"frame-00000_poisson.{ext}", force="mesh", process=False)
              for ext in ("ply", "obj", "glb")}
    assert len(meshes["ply"].vertices) > 100
    for ext in ("obj", "glb"):
        assert len(meshes[ext].vertices) == len(meshes["ply"].vertices), ext
        assert len(meshes[ext].faces) == len(meshes["ply"].faces), ext
        np.testing.assert_allclose(meshes[ext].vertices, meshes["ply"].vertices, atol=1e-6)

    plain = tmp_path / "plain"  # --meshes with no value keeps its old meaning: PLY meshes
    assert _animate(trained_run, plain, "--frames", "1", "--meshes", "--set", "output_normals=template") == 0
    assert sorted(p.name for p in plain.iterdir() if "poisson" in p.name) == ["frame-00000_poisson.ply"]


@pytest.mark.parametrize("argv, flag", [(["--format", "xyz"], "--format"), (["--format", ","], "--format"),
                                        (["--format", "ply,stl"], "--format"), (["--meshes", "stl"], "--meshes")])
def test_bad_formats_are_one_line_with_exit_2(argv, flag, tmp_path, capsys):
    assert _animate(tmp_path / "no-run", tmp_path / "out", *argv) == 2  # refused before the run is read
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"fite: error: {flag} ") and "expected one of" in err[0], err
    assert not (tmp_path / "out").exists()
