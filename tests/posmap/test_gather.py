"""Per-pose posmaps as a gather of posed template vertices (method §4.1, §4.3, §4.5)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import trimesh

from fite.body import forward_kinematics
from fite.errors import ShapeError
from fite.posmap import (
    PUBLISHED_VIEWS,
    PosmapTemplate,
    frame_template,
    gather_posmaps,
    rasterize_template,
    rasterize_template_reference,
    repose_template,
    template_posed_vertices,
    unpose_template,
)

ATOL_F32 = 1e-5  # float32 through FK, chained 4×4 products and a 3-term barycentric sum
ATOL_F64 = 1e-9


def _template(body, dtype=torch.float64):
    v_c = body.posed_vertices(body.canonical_pose(15.0)).to(dtype)
    return v_c, body.faces, body.weights.to(dtype)


def _interpolate(raster, faces, attr: np.ndarray) -> np.ndarray:
    """Naive per-pixel barycentric blend (K, H, W, C): the published shader's output."""
    K, H, W = raster.mask.shape
    out = np.zeros((K, H, W, attr.shape[-1]))
    f = faces.numpy()
    for k, r, c in zip(*np.nonzero(raster.mask.numpy()), strict=True):
        face = f[raster.pix_to_face[k, r, c]]
        out[k, r, c] = (raster.bary[k, r, c].numpy()[:, None] * attr[face]).sum(0)
    return out


def _naive_lbs(x_t: np.ndarray, w: np.ndarray, A: np.ndarray) -> np.ndarray:
    """One blended 4×4 product per point."""
    out = np.zeros_like(x_t)
    for i, (x, wi) in enumerate(zip(x_t, w, strict=True)):
        T = np.tensordot(wi, A, axes=1)
        out[i] = T[:3, :3] @ x + T[:3, 3]
    return out


def _random_pose(body, batch, seed=0, root=0.0):
    g = torch.Generator().manual_seed(seed)
    pose = body.tpose + 0.4 * torch.randn(batch, body.num_joints, 3, generator=g, dtype=torch.float64)
    pose[:, 0] = root
    return pose


def test_repose_matches_naive_lbs_and_ignores_the_root(tiny):
    v_c, _, w = _template(tiny)
    x_t = unpose_template(v_c, w, tiny)
    pose = _random_pose(tiny, 2)
    x_d = repose_template(x_t, w, tiny, pose)
    assert x_d.shape == (2, len(v_c), 3) and x_d.dtype == torch.float64
    A = forward_kinematics(pose, tiny.joints, tiny.parents).A.numpy()
    for b in range(2):
        np.testing.assert_allclose(x_d[b], _naive_lbs(x_t.numpy(), w.numpy(), A[b]), atol=ATOL_F64)
    rotated = pose.clone()
    rotated[:, 0] = torch.tensor([0.3, -1.2, 0.5], dtype=torch.float64)
    torch.testing.assert_close(repose_template(x_t, w, tiny, rotated), x_d, atol=ATOL_F64, rtol=0)
    kept = repose_template(x_t, w, tiny, rotated, remove_root=False)
    assert float((kept - x_d).abs().max()) > 0.1


@pytest.mark.parametrize("name", ["tiny", "anny_body"])
def test_canonical_pose_posmap_equals_canonical_positions(name, request):
    body = request.getfixturevalue(name)
    assert torch.equal(body.canonical_pose(15.0)[0], torch.zeros(3, dtype=body.tpose.dtype))
    v_c, faces, w = _template(body, torch.float32)
    tmpl = PosmapTemplate.build(v_c, faces, w, body, size=48)
    pose = body.canonical_pose(15.0)[None].float()
    x_d = tmpl.posed_vertices(pose)
    torch.testing.assert_close(x_d[0], v_c, atol=ATOL_F32, rtol=0)
    torch.testing.assert_close(template_posed_vertices(v_c, w, body, pose)[0], v_c,
                               atol=ATOL_F32, rtol=0)
    maps = tmpl.posmaps(pose)
    assert maps.shape == (1, 4, 3, 48, 48) and maps.dtype == torch.float32
    expected = _interpolate(tmpl.raster, faces, v_c.numpy().astype(np.float64))
    np.testing.assert_allclose(maps[0].permute(0, 2, 3, 1), expected, atol=ATOL_F32)
    assert float(maps[0].permute(1, 0, 2, 3)[:, ~tmpl.raster.mask].abs().max()) == 0.0


def test_gather_equals_a_fresh_rasterisation_of_the_same_pose(smpl_like):
    """The published way: draw the canonical mesh with posed positions as colours, every frame."""
    v_c, faces, w = _template(smpl_like)
    framing = frame_template(v_c)
    raster = rasterize_template(v_c, faces, PUBLISHED_VIEWS, framing, 24)
    pose = _random_pose(smpl_like, 3, seed=1, root=0.7)
    x_d = template_posed_vertices(v_c, w, smpl_like, pose)
    maps = gather_posmaps(raster, x_d)
    assert maps.shape == (3, 4, 3, 24, 24) and maps.dtype == torch.float64
    fresh = rasterize_template_reference(v_c, faces, PUBLISHED_VIEWS, framing, 24)
    for b in range(3):
        np.testing.assert_allclose(maps[b].permute(0, 2, 3, 1),
                                   _interpolate(fresh, faces, x_d[b].numpy()), atol=ATOL_F32)
    buf = torch.full_like(maps, 0.0)
    gather_posmaps(raster, x_d, out=buf)
    gather_posmaps(raster, x_d.flip(0), out=buf)  # reuse: covered pixels are overwritten
    torch.testing.assert_close(buf, maps.flip(0), atol=0, rtol=0)


def test_projected_points_land_where_their_surface_was_drawn(tiny):
    v_c, faces, w = _template(tiny, torch.float32)
    size = 40
    tmpl = PosmapTemplate.build(v_c, faces, w, tiny, size=size)
    maps = tmpl.posmaps(tiny.canonical_pose(15.0)[None].float())[0]  # (4, 3, H, W)
    r = tmpl.raster
    rng = np.random.default_rng(0)
    for k in range(4):
        rows, cols = np.nonzero(r.mask[k].numpy())
        pick = rng.choice(len(rows), size=min(30, len(rows)), replace=False)
        rows, cols = rows[pick], cols[pick]
        face = r.pix_to_face[k, rows, cols]
        p = (r.bary[k, rows, cols][:, :, None] * v_c[faces[face]]).sum(1)  # visible points (N, 3)
        grid = tmpl.project(p)[k]  # (N, 2)
        col = torch.floor((grid[:, 0] + 1) * size / 2).long()
        row = torch.floor((grid[:, 1] + 1) * size / 2).long()
        assert torch.equal(r.pix_to_face[k, row, col], face)
        read = F.grid_sample(maps[k][None], grid[None, :, None], align_corners=False)
        torch.testing.assert_close(read[0, :, :, 0].T, p, atol=ATOL_F32, rtol=0)


def test_gradients_flow_through_the_gather(tiny):
    ico = trimesh.creation.icosphere(subdivisions=0, radius=0.5)
    v = torch.from_numpy(np.asarray(ico.vertices))
    raster = rasterize_template(v, ico.faces, PUBLISHED_VIEWS, frame_template(v), 10)
    g = torch.Generator().manual_seed(0)
    x = (v[None] + 0.01 * torch.randn(2, *v.shape, generator=g, dtype=torch.float64))
    assert torch.autograd.gradcheck(lambda x: gather_posmaps(raster, x), (x.requires_grad_(),))
    # The autograd path and the in-place no-grad path give the same posmaps.
    torch.testing.assert_close(gather_posmaps(raster, x).detach(),
                               gather_posmaps(raster, x.detach()), atol=ATOL_F64, rtol=0)
    # And back to the pose through LBS (the posmap as a function of the pose).
    v_c, faces, w = _template(tiny)
    tmpl = PosmapTemplate.build(v_c.float(), faces, w.float(), tiny, size=12)
    pose = tiny.canonical_pose(15.0)[None].float().requires_grad_()
    tmpl.posmaps(pose).square().sum().backward()
    assert pose.grad is not None and bool(torch.isfinite(pose.grad).all())
    assert float(pose.grad[0, 1:].abs().sum()) > 0 and float(pose.grad[0, 0].abs().sum()) == 0


def test_gather_checks_shapes(tiny):
    v_c, faces, w = _template(tiny)
    raster = rasterize_template(v_c, faces, PUBLISHED_VIEWS, frame_template(v_c), 8)
    with pytest.raises(ShapeError, match="posed_vertices"):
        gather_posmaps(raster, v_c)
    with pytest.raises(ShapeError, match="out"):
        gather_posmaps(raster, v_c[None], out=torch.zeros(1, 4, 3, 8, 9, dtype=torch.float64))


def test_template_moves_between_devices(tiny):
    v_c, faces, w = _template(tiny, torch.float32)
    tmpl = PosmapTemplate.build(v_c, faces, w, tiny, size=8)
    moved = tmpl.to("cpu")
    assert moved.x_t is tmpl.x_t and moved.raster is tmpl.raster
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    pose = tiny.canonical_pose(15.0)[None].float()
    gpu = tmpl.to("cuda").posmaps(pose.cuda())
    torch.testing.assert_close(gpu.cpu(), tmpl.posmaps(pose), atol=ATOL_F32, rtol=0)
