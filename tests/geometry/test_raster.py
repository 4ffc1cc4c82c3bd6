"""Numba rasteriser and splatting against brute-force references and analytic cases."""

from __future__ import annotations

import numpy as np
import pytest

from fite.errors import ShapeError
from fite.geometry.raster import (
    interpolate_vertex_attributes,
    rasterize_triangles,
    rasterize_triangles_reference,
    splat_points,
)

BARY_ATOL = 1e-6  # task contract; both paths use float64, differences are ~1e-13
EDGE_EPS = 1e-6  # a pixel centre this close (in barycentric terms) to an edge may go either way


def _random_soup(rng, num_faces: int, H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    centres = rng.uniform([0, 0, 0], [W, H, 1], size=(num_faces, 1, 3))
    tri = centres + rng.normal(scale=[W / 5, H / 5, 0.2], size=(num_faces, 3, 3))
    return tri.reshape(-1, 3), np.arange(3 * num_faces).reshape(-1, 3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_numba_matches_reference(seed):
    rng = np.random.default_rng(seed)
    H, W = 24, 31
    uvz, faces = _random_soup(rng, 40, H, W)
    fast = rasterize_triangles(uvz, faces, (H, W))
    ref = rasterize_triangles_reference(uvz, faces, (H, W))
    assert fast.pix_to_face.shape == (H, W) and fast.pix_to_face.dtype == np.int64
    assert fast.bary.shape == (H, W, 3) and fast.depth.shape == (H, W)
    assert ref.mask.sum() > 0.3 * H * W
    differ = fast.pix_to_face != ref.pix_to_face
    near_edge = ref.bary.min(-1) < EDGE_EPS
    assert not (differ & ~near_edge).any()
    same = ~differ & ref.mask
    np.testing.assert_allclose(fast.bary[same], ref.bary[same], atol=BARY_ATOL)
    np.testing.assert_allclose(fast.depth[same], ref.depth[same], atol=BARY_ATOL)
    assert np.isinf(fast.depth[~fast.mask]).all() and (fast.bary[~fast.mask] == 0).all()


def test_barycentrics_reproduce_pixel_centres(rng):
    uvz, faces = _random_soup(rng, 10, 20, 20)
    fr = rasterize_triangles(uvz, faces, 20)
    rows, cols = np.nonzero(fr.mask)
    tri = uvz[faces[fr.pix_to_face[rows, cols]]]  # (P, 3, 3)
    p = (fr.bary[rows, cols][:, :, None] * tri).sum(1)
    np.testing.assert_allclose(p[:, 0], cols + 0.5, atol=1e-9)
    np.testing.assert_allclose(p[:, 1], rows + 0.5, atol=1e-9)
    assert (fr.bary[fr.mask] >= 0).all()
    np.testing.assert_allclose(fr.bary[fr.mask].sum(-1), 1.0, atol=1e-12)


@pytest.mark.parametrize("order", [(0, 1), (1, 0)])
def test_near_triangle_hides_far_one(order):
    near = [[2, 2, 0.1], [18, 2, 0.1], [2, 18, 0.1]]
    far = [[1, 1, 5.0], [19, 1, 5.0], [1, 19, 5.0]]
    tris = [near, far]
    uvz = np.array([tris[order[0]], tris[order[1]]], dtype=float).reshape(-1, 3)
    fr = rasterize_triangles(uvz, [[0, 1, 2], [3, 4, 5]], 20)
    near_id = order.index(0)
    assert fr.pix_to_face[5, 5] == near_id and fr.depth[5, 5] == pytest.approx(0.1)
    assert fr.pix_to_face[1, 1] == 1 - near_id  # only the far one covers this corner


def test_pixel_centre_convention():
    # A square covering columns 0..3 exactly: pixel centres 0.5..3.5 are inside.
    uvz = np.array([[0, 0, 0], [4, 0, 0], [4, 2, 0], [0, 2, 0]], dtype=float)
    fr = rasterize_triangles(uvz, [[0, 1, 2], [0, 2, 3]], (4, 6))
    expected = np.zeros((4, 6), bool)
    expected[:2, :4] = True
    np.testing.assert_array_equal(fr.mask, expected)


def test_interpolate_vertex_attributes(rng):
    uvz, faces = _random_soup(rng, 8, 16, 16)
    fr = rasterize_triangles(uvz, faces, 16)
    out = interpolate_vertex_attributes(fr, faces, uvz[:, :2])  # interpolating u, v gives centres
    rows, cols = np.nonzero(fr.mask)
    np.testing.assert_allclose(out[rows, cols], np.stack([cols + 0.5, rows + 0.5], 1), atol=1e-9)
    assert (out[~fr.mask] == 0).all()


def _splat_reference(uvz, H, W, r):
    rows, cols = np.mgrid[0:H, 0:W]
    d2 = (cols[..., None] + 0.5 - uvz[:, 0]) ** 2 + (rows[..., None] + 0.5 - uvz[:, 1]) ** 2
    z = np.where(d2 <= r * r, uvz[:, 2], np.inf)  # (H, W, N)
    best = z.argmin(-1)
    hit = np.isfinite(z.min(-1))
    return np.where(hit, best, -1)


def test_splat_matches_reference(rng):
    H, W = 30, 25
    uvz = rng.uniform([0, 0, 0], [W, H, 1], size=(60, 3))
    fr = splat_points(uvz, (H, W), radius=2.3)
    np.testing.assert_array_equal(fr.pix_to_face, _splat_reference(uvz, H, W, 2.3))
    assert np.isinf(fr.depth[~fr.mask]).all()


def test_splat_disc_area_and_depth():
    fr = splat_points(np.array([[10.5, 10.5, 1.0], [11.5, 10.5, 0.5]]), 21, radius=[3.0, 0.0])
    # Lattice points within 3 of a pixel centre: 29; the second point covers its own pixel only.
    assert fr.mask.sum() == 29
    assert fr.pix_to_face[10, 11] == 1 and fr.pix_to_face[10, 10] == 0


def test_bad_inputs():
    with pytest.raises(ShapeError, match="uvz"):
        rasterize_triangles(np.zeros((3, 2)), [[0, 1, 2]], 8)
    with pytest.raises(ShapeError, match="faces"):
        rasterize_triangles(np.zeros((3, 3)), [[0, 1, 3]], 8)
    with pytest.raises(ShapeError, match="NaN"):
        splat_points(np.full((2, 3), np.nan), 8)
