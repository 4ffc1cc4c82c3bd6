"""The one-time z-buffer rasteriser against a brute-force ray–triangle reference (method §4.1)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from fite.errors import ShapeError
from fite.posmap import (
    PUBLISHED_VIEWS,
    PosmapFraming,
    PosmapView,
    frame_template,
    rasterize_template,
    rasterize_template_reference,
)

EDGE_EPS = 1e-4  # pixel centres closer than this (in barycentric units) to an edge are "on" it
BARY_ATOL = 1e-5  # barycentrics agree within 1e-5 (float32 storage, ~6e-8)
FRONT = (PosmapView("front", 0.0, 0.0, 1.0),)  # camera on +z, no stretch


def _check_against_reference(v, f, size):
    framing = frame_template(v)
    fast = rasterize_template(v, f, PUBLISHED_VIEWS, framing, size).validate()
    ref = rasterize_template_reference(v, f, PUBLISHED_VIEWS, framing, size)
    K, H, W = 4, *((size, size) if isinstance(size, int) else size)
    assert fast.pix_to_face.shape == (K, H, W) and fast.pix_to_face.dtype == torch.int64
    assert fast.bary.shape == (K, H, W, 3) and fast.bary.dtype == torch.float32
    assert fast.mask.dtype == torch.bool
    off_edge = ref.bary.min(-1).values > EDGE_EPS
    assert int(off_edge.sum()) > 50
    assert torch.equal(fast.pix_to_face[off_edge], ref.pix_to_face[off_edge])
    torch.testing.assert_close(fast.bary[off_edge], ref.bary[off_edge], atol=BARY_ATOL, rtol=0)
    # The fast one covers nothing the reference misses, away from edges.
    extra = (fast.bary.min(-1).values > EDGE_EPS) & (ref.pix_to_face < 0)
    assert int(extra.sum()) == 0
    return fast, ref


def test_rasteriser_matches_brute_force_on_the_tiny_body(tiny):
    v = tiny.posed_vertices(tiny.canonical_pose(15.0)).numpy()
    fast, ref = _check_against_reference(v, tiny.faces.numpy(), (40, 32))
    # Off-edge agreement is the contract; in practice the two agree almost everywhere.
    assert float((fast.pix_to_face == ref.pix_to_face).float().mean()) > 0.99


def test_rasteriser_matches_brute_force_on_overlapping_shapes():
    """Interpenetrating closed shapes: the depth test decides most pixels."""
    a = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    b = trimesh.creation.box(extents=(0.5, 0.2, 0.5)).apply_translation((0.15, 0.1, 0.05))
    mesh = trimesh.util.concatenate([a, b])
    _check_against_reference(np.asarray(mesh.vertices), np.asarray(mesh.faces), 32)


def _square(z: float) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[-0.5, -0.5, z], [0.5, -0.5, z], [0.5, 0.5, z], [-0.5, 0.5, z]])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def test_nearest_is_the_largest_z_and_ties_go_to_the_lower_face():
    far, ff = _square(-0.2)
    near, fn = _square(0.3)
    framing = PosmapFraming(torch.zeros(3, dtype=torch.float64), 1.0)
    for order in ((far, ff, near, fn), (near, fn, far, ff)):
        v = np.concatenate([order[0], order[2]])
        f = np.concatenate([order[1], order[3] + 4])
        r = rasterize_template(v, f, FRONT, framing, 8)
        near_faces = (0, 1) if order[0] is near else (2, 3)
        hit = r.pix_to_face[0][r.mask[0]]
        assert bool(torch.isin(hit, torch.tensor(near_faces)).all())
    v, f = _square(0.0)
    r = rasterize_template(np.concatenate([v, v]), np.concatenate([f, f + 4]), FRONT, framing, 8)
    assert int(r.pix_to_face.max()) == 1  # exact duplicates: the lower face ids win


def test_row_zero_is_the_top_and_pixel_centres_are_sampled():
    # A triangle above y = 0 covers only the top half; one with a vertex just short of a pixel
    # centre does not cover that centre.
    v = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    f = np.array([[0, 1, 2]])
    framing = PosmapFraming(torch.zeros(3, dtype=torch.float64), 1.0)
    r = rasterize_template(v, f, FRONT, framing, 8)
    rows = torch.nonzero(r.mask[0])[:, 0]
    assert int(rows.min()) == 0 and int(rows.max()) == 3
    np.testing.assert_allclose(r.bary[r.mask].sum(-1), 1.0, atol=1e-6)
    # x_ndc of column 4's centre is 1/8; a triangle reaching 0.124 misses it.
    v2 = np.array([[-1.0, -1.0, 0.0], [0.124, -1.0, 0.0], [-1.0, 1.0, 0.0]])
    r2 = rasterize_template(v2, f, FRONT, framing, 8)
    assert not bool(r2.mask[0, :, 4:].any()) and bool(r2.mask[0, 7, 3])


def test_gather_form_matches_the_pixel_form(tiny):
    v = tiny.posed_vertices(tiny.canonical_pose(15.0)).numpy()
    f = tiny.faces.numpy()
    r = rasterize_template(v, f, PUBLISHED_VIEWS, frame_template(v), 16)
    P = int(r.mask.sum())
    assert r.num_covered == P and r.source_index.shape == (3, 3 * P)
    k, row, col = torch.nonzero(r.mask, as_tuple=True)
    faces = torch.from_numpy(f)[r.pix_to_face[k, row, col]]  # (P, 3)
    for c in range(3):
        sl = slice(c * P, (c + 1) * P)
        assert torch.equal(r.source_index[:, sl], (3 * faces + c).T)
        assert torch.equal(r.source_weight[:, sl], r.bary[k, row, col].T)
        assert torch.equal(r.target_index[sl], (3 * k + c) * 256 + row * 16 + col)


def test_rasterize_template_rejects_bad_input(tiny):
    v = tiny.vertices.numpy()
    framing = frame_template(v)
    with pytest.raises(ShapeError, match="faces"):
        rasterize_template(v, np.array([[0, 1, len(v)]]), PUBLISHED_VIEWS, framing, 8)
    with pytest.raises(ShapeError, match="v_c"):
        rasterize_template(v[:, :2], tiny.faces, PUBLISHED_VIEWS, framing, 8)
    with pytest.raises(ShapeError, match="size"):
        rasterize_template(v, tiny.faces, PUBLISHED_VIEWS, framing, 0)
