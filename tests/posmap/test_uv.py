"""UV posmaps: the raster against a brute-force search, the gather against the body's own LBS, frames,
UV template OBJs and xatlas layouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fite.errors import DataError
from fite.posmap.uv import UVLayout, UVPosmap, load_uv_obj, rasterize_uv, uv_layout_for, uv_picture
from fite.testing import random_pose, smpl_like_body


def _grid_layout(num_faces: int) -> UVLayout:
    """Every face its own right triangle in a cell of a square atlas (all edges are seams)."""
    n = int(np.ceil(np.sqrt(num_faces)))
    i, j = np.divmod(np.arange(num_faces), n)
    cell = 1.0 / n
    base = np.stack([j * cell, i * cell], axis=1)
    corners = np.stack([base + [0.05 * cell, 0.05 * cell], base + [0.9 * cell, 0.1 * cell],
                        base + [0.1 * cell, 0.9 * cell]], axis=1)  # (F, 3, 2)
    return UVLayout(corners.reshape(-1, 2), np.arange(3 * num_faces).reshape(-1, 3), "grid")


@pytest.fixture(scope="module")
def body():
    return smpl_like_body()


def test_raster_matches_brute_force_search_off_edges():
    """Each pixel centre against every UV triangle (exact barycentrics, no shared code)."""
    rng = np.random.default_rng(0)
    F, S = 12, 48
    layout = _grid_layout(F)
    body_faces = rng.permutation(3 * F).reshape(F, 3)  # any body vertex ids
    r = rasterize_uv(layout, body_faces, S)
    rows, cols = np.mgrid[0:S, 0:S]
    p = np.stack([(cols + 0.5) / S, 1 - (rows + 0.5) / S], axis=-1).reshape(-1, 2)  # pixel centres in uv
    t = layout.uv[layout.faces]  # (F, 3, 2)
    T = np.stack([t[:, 0] - t[:, 2], t[:, 1] - t[:, 2]], axis=2)  # (F, 2, 2) columns
    lam = np.linalg.solve(T[None], (p[:, None] - t[None, :, 2])[..., None])[..., 0]  # (P, F, 2)
    bary = np.concatenate([lam, 1 - lam.sum(-1, keepdims=True)], axis=-1)  # (P, F, 3)
    inside = (bary > 1e-6).all(-1)
    assert (inside.sum(1) <= 1).all()
    hit = inside.any(1)
    face = np.where(hit, inside.argmax(1), -1)
    edge = ((bary > -1e-6) & (bary < 1e-6)).any(-1).any(-1)  # pixels within rounding of an edge
    got = r.pix_to_face[0].numpy().reshape(-1)
    keep = ~edge
    assert hit[keep].sum() > 100
    np.testing.assert_array_equal(got[keep], face[keep])
    ok = keep & hit
    np.testing.assert_allclose(r.bary[0].numpy().reshape(-1, 3)[ok], bary[ok, face[ok]], atol=1e-6)
    # the gather's form: corner ids are the body's, so a pose's posmap interpolates body vertices
    assert r.num_views == 1 and r.num_covered == int(hit[keep].sum() + (got[edge] >= 0).sum())


def test_gather_equals_body_lbs_and_frames(body):
    layout = _grid_layout(len(body.faces))
    uvp = UVPosmap.build(body, layout, input_size=32, query_size=128)
    assert uvp.num_points == int(uvp.query_raster.mask.sum()) > 1000
    rng = np.random.default_rng(3)
    pose = torch.stack([torch.as_tensor(random_pose(body.num_joints, scale=0.5, rng=rng)).reshape(-1, 3)
                        for _ in range(3)]).float()
    v = body.posed_vertices(pose.double())  # the body's own LBS, float64
    q = uvp.query_points(uvp.posed_vertices(pose))
    f, b = uvp.query_faces.numpy(), uvp.query_bary.double().numpy()
    ref = (v.numpy()[:, f] * b[None, :, :, None]).sum(2)
    assert np.abs(q.numpy() - ref).max() <= 1e-6
    # input posmaps: the same body with the root rotation removed, zero outside the layout
    pm = uvp.input_posmaps(pose)
    assert pm.shape == (3, 1, 3, 32, 32)
    assert torch.all(pm[:, 0].abs().sum(1)[:, ~uvp.input_raster.mask[0]] == 0)
    no_root = pose.clone()
    no_root[:, 0] = body.tpose[0]
    v0 = body.posed_vertices(no_root.double()).float()
    np.testing.assert_allclose(uvp.posed_vertices(pose, remove_root=True).numpy(), v0.numpy(), atol=1e-5)
    # frames: a pose of the root alone rotates every bone, so every frame is that rotation
    from fite.body import axis_angle_to_matrix

    root = torch.zeros(1, body.num_joints, 3)
    root[0, 0] = torch.tensor([0.3, -0.5, 0.2])
    R = uvp.query_frames(root)
    np.testing.assert_allclose(R[0].numpy(), np.broadcast_to(axis_angle_to_matrix(root[0, :1])[0].numpy(),
                                                             R[0].shape), atol=1e-6)
    # normals are unit and on the outer side of the face each pixel lies on (the mesh's winding)
    vp = body.vertices.float()
    n = uvp.query_normals(vp[None])[0]
    np.testing.assert_allclose(n.norm(dim=-1).numpy(), 1.0, atol=1e-5)
    a, b, c = (vp[uvp.query_faces[:, k]] for k in range(3))
    face_n = torch.nn.functional.normalize(torch.linalg.cross(b - a, c - a), dim=-1)
    assert float((n * face_n).sum(-1).gt(0).float().mean()) > 0.97
    img = uv_picture(uvp, size=64)
    assert img.shape == (64, 64, 3) and (img < 255).any() and (img == 255).any()


def test_uv_template_obj_any_face_order(body, tmp_path):
    layout = _grid_layout(len(body.faces))
    rng = np.random.default_rng(1)
    order = rng.permutation(len(body.faces))
    shift = rng.integers(0, 3, len(order))  # rotate each face's corners
    cols = (np.arange(3)[None] + shift[:, None]) % 3
    fv = np.take_along_axis(body.faces.numpy()[order], cols, axis=1)
    ft = np.take_along_axis(layout.faces[order], cols, axis=1)
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in body.vertices.numpy()]
    lines += [f"vt {u:.9f} {v:.9f}" for u, v in layout.uv]
    lines += [f"f {a + 1}/{i + 1} {b + 1}/{j + 1} {c + 1}/{k + 1}" for (a, b, c), (i, j, k) in zip(fv, ft, strict=True)]
    path = tmp_path / "uv.obj"
    path.write_text("\n".join(lines) + "\n")
    got = load_uv_obj(path, body)
    np.testing.assert_allclose(got.uv[got.faces], layout.uv[layout.faces], atol=1e-8)
    assert uv_layout_for(body, path).source == str(path)
    bad = tmp_path / "bad.obj"
    bad.write_text("\n".join(lines[:-5]) + "\n")
    with pytest.raises(DataError, match="faces are not in the OBJ"):
        load_uv_obj(bad, body)


def test_xatlas_layout_for_a_body_without_one(body):
    pytest.importorskip("xatlas")
    layout = uv_layout_for(body)
    assert layout.source == "xatlas" and layout.faces.shape == tuple(body.faces.shape)
    uvp = UVPosmap.build(body, layout, input_size=32, query_size=64)
    assert uvp.num_points > 0.3 * 64 * 64
