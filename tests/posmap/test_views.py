"""Views, framing and projection (method §4.1, §4.3)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fite.errors import ShapeError
from fite.posmap import (
    FRAME_MARGIN,
    PUBLISHED_VIEWS,
    frame_template,
    project_points,
    published_framing,
    rasterize_template,
    view_matrices,
)

ATOL_TABLE = 1e-4  # the method's table prints 4 decimals
ATOL_F64 = 1e-9  # float64 through one 4×4 product
OUTFITS = ("tights", "skirt", "long-dress")

# method §4.1 table: (row0, row1) of S·Rx·Ry per view, y_shift 0.25 added to row 1.
PUBLISHED_ROWS = {
    "rightfront": ((0.8839, 0, 0.8839), (0.3536, 0.866, -0.3536)),
    "rightback": ((-0.8839, 0, 0.8839), (-0.3536, 0.866, -0.3536)),
    "leftback": ((-0.8839, 0, -0.8839), (-0.3536, 0.866, 0.3536)),
    "leftfront": ((0.8839, 0, -0.8839), (0.3536, 0.866, 0.3536)),
}


def test_published_matrices_match_the_method_table():
    M = view_matrices(PUBLISHED_VIEWS, published_framing())
    assert M.shape == (4, 4, 4) and M.dtype == torch.float64
    for k, view in enumerate(PUBLISHED_VIEWS):
        row0, row1 = PUBLISHED_ROWS[view.name]
        np.testing.assert_allclose(M[k, 0, :3], row0, atol=ATOL_TABLE)
        np.testing.assert_allclose(M[k, 1, :3], row1, atol=ATOL_TABLE)
        np.testing.assert_allclose(M[k, :2, 3], (0.0, 0.25), atol=ATOL_F64)  # x, y_shift
        # The camera sits on the +z' side: z' grows towards the viewer (a unit, orthogonal row).
        np.testing.assert_allclose(torch.linalg.norm(M[k, 2, :3]), 1.0, atol=ATOL_F64)


def test_project_points_reads_pixel_centres_with_grid_sample():
    """A point at the centre of pixel (r, c) samples exactly that pixel (align_corners=False)."""
    H, W = 6, 10
    framing = published_framing()
    M = view_matrices(PUBLISHED_VIEWS[:1], framing)[0]
    image = torch.arange(H * W, dtype=torch.float64).reshape(1, 1, H, W)
    rows, cols = np.mgrid[0:H, 0:W]
    ndc = np.stack([(2 * cols + 1) / W - 1, 1 - (2 * rows + 1) / H, np.zeros_like(rows * 1.0),
                    np.ones_like(rows * 1.0)], -1).reshape(-1, 4)
    p = torch.from_numpy(ndc @ np.linalg.inv(M.numpy()).T)[:, :3]  # canonical points
    grid = project_points(p, PUBLISHED_VIEWS[:1], framing)  # (1, N, 2)
    assert grid.shape == (1, H * W, 2) and grid.dtype == torch.float64
    read = F.grid_sample(image, grid[:, None], align_corners=False)[0, 0, 0]
    np.testing.assert_allclose(read, np.arange(H * W), atol=1e-9)
    assert bool((grid[0, :W, 1] < 0).all())  # row 0 is the top: negative grid y


def _assert_framed(v: np.ndarray, faces: np.ndarray | None = None) -> None:
    framing = frame_template(v)
    grid = project_points(torch.from_numpy(v), PUBLISHED_VIEWS, framing)  # (4, V, 2)
    extent = float(grid.abs().max())
    assert extent <= FRAME_MARGIN + 1e-9
    # Tight: either the published metric scale, or exactly filling the margin.
    assert framing.scale == 1.0 or math.isclose(extent, FRAME_MARGIN, rel_tol=1e-9)
    if faces is not None:  # independent check: nothing is drawn on the border pixels
        mask = rasterize_template(v, faces, PUBLISHED_VIEWS, framing, 64).mask
        assert int(mask.sum()) > 0
        border = mask[:, [0, -1]].sum() + mask[:, :, [0, -1]].sum()
        assert int(border) == 0


@pytest.mark.parametrize("name", ["tiny", "smpl_like"])
def test_framing_of_the_test_bodies(name, request):
    body = request.getfixturevalue(name)
    v = body.posed_vertices(body.canonical_pose(15.0)).numpy()
    _assert_framed(v, body.faces.numpy())


def test_framing_of_anny_at_the_canonical_pose(anny_body):
    v = anny_body.posed_vertices(anny_body.canonical_pose(15.0)).numpy()
    _assert_framed(v, anny_body.faces.numpy())
    # Anny's origin is at the pelvis: the published SMPL placement pushes the head out of the top.
    grid = project_points(torch.from_numpy(v), PUBLISHED_VIEWS, published_framing())
    assert float(grid[..., 1].min()) < -1.0  # grid y −1 = top edge


@pytest.mark.parametrize("outfit", OUTFITS)
def test_framing_of_every_synthetic_outfit(outfit, anny_build):
    """The synthetic subjects (fite synth) are Anny plus one of these outfits, canonical pose."""
    from fite.synth.deform import pose_body_visible, pose_outfit
    from fite.synth.garments import make_outfit

    body = anny_build.body
    pose = body.canonical_pose(15.0)
    o = make_outfit(outfit, anny_build)
    parts = [pose_body_visible(o, body, pose)] + pose_outfit(o, body, pose)
    v = np.concatenate([p[0] for p in parts])
    offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
    f = np.concatenate([p[1] + off for p, off in zip(parts, offsets, strict=True)])
    _assert_framed(v, f)


def test_framing_shrinks_a_large_template(tiny):
    v = 3.0 * tiny.posed_vertices(tiny.canonical_pose(15.0)).numpy()
    framing = frame_template(v)
    assert framing.scale < 1.0
    _assert_framed(v)
    np.testing.assert_allclose(framing.centre, 0.5 * (v.min(0) + v.max(0)), atol=ATOL_F64)


def test_frame_template_rejects_bad_input():
    with pytest.raises(ShapeError, match="v_c"):
        frame_template(np.zeros((5, 2)))
    with pytest.raises(ShapeError, match="empty"):
        frame_template(np.zeros((0, 3)))
