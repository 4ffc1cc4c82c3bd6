"""Shaded renders: analytic silhouettes, depth order, view conventions, colours, sizes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from fite.errors import NonFiniteError, ShapeError
from fite.geometry.mesh import vertex_normals
from fite.viz.camera import Framing, View
from fite.viz.render import error_colors, render_mesh, render_points

WHITE = np.array([255, 255, 255], np.uint8)
MIN_IOU = 0.98


def _fg(img: np.ndarray) -> np.ndarray:
    return (img != WHITE).any(-1)


def _box(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(extents=hi - lo).apply_translation((lo + hi) / 2)


@pytest.mark.parametrize("view", ["front", "side", "three_quarter", "top"])
@pytest.mark.parametrize("points", [False, True])
def test_sphere_silhouette_is_the_analytic_disc(view, points):
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    fr = Framing(np.zeros(3), 200.0)  # radius 100 px, centred in a 256² picture
    if points:
        # Dense and small splats: a splat radius r dilates the silhouette by up to r pixels.
        pts = np.random.default_rng(0).normal(size=(200_000, 3))
        pts *= 0.5 / np.linalg.norm(pts, axis=1, keepdims=True)
        img = render_points(pts, pts, view=View.named(view), size=256, framing=fr, radius=0.8)
    else:
        img = render_mesh(sphere.vertices, sphere.faces, View.named(view), size=256, framing=fr)
    rows, cols = np.mgrid[0:256, 0:256]
    disc = (cols + 0.5 - 128) ** 2 + (rows + 0.5 - 128) ** 2 <= 100**2
    fg = _fg(img)
    assert (fg & disc).sum() / (fg | disc).sum() > MIN_IOU


def test_sizes_and_not_blank():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    for size, shape in ((64, (64, 64, 3)), ((48, 80), (48, 80, 3))):
        for ss in (1, 3):
            img = render_mesh(sphere.vertices, sphere.faces, size=size, supersample=ss)
            assert img.shape == shape and img.dtype == np.uint8
            fg = _fg(img)
            assert 0.2 < fg.mean() < 0.95
            assert img[fg].std() > 5  # shaded, not one flat colour
    img = render_points(sphere.vertices, size=(40, 30))
    assert img.shape == (40, 30, 3) and _fg(img).any()


def test_near_box_hides_far_box():
    near = _box([-0.2, -0.2, 0.5], [0.2, 0.2, 0.6])
    far = _box([-0.5, -0.5, -0.6], [0.5, 0.5, -0.5])
    mesh = trimesh.util.concatenate([far, near])
    colors = np.zeros((len(mesh.faces), 3))
    colors[: len(far.faces)] = (0, 0, 1)
    colors[len(far.faces):] = (1, 0, 0)
    img = render_mesh(mesh.vertices, mesh.faces, View.named("front"), size=64, colors=colors)
    assert img[32, 32, 0] > 100 and img[32, 32, 2] == 0  # the near red box
    assert img[4, 32, 2] > 100 and img[4, 32, 0] == 0  # the far blue box beyond it
    back = render_mesh(mesh.vertices, mesh.faces, View.named("back"), size=64, colors=colors)
    assert back[32, 32, 2] > 100 and back[32, 32, 0] == 0  # seen from behind, the blue one is nearer


def test_front_view_is_upright_and_mirrored_like_a_person_facing_us():
    torso = _box([-0.2, -0.8, -0.1], [0.2, 0.8, 0.1])
    head = trimesh.creation.icosphere(radius=0.15).apply_translation([0, 1.0, 0])  # +Y
    hand = trimesh.creation.icosphere(radius=0.1).apply_translation([0.5, 0, 0])  # body's left +X
    nose = _box([-0.05, 0.3, 0.1], [0.05, 0.4, 0.3])  # on the front (+Z)
    parts = [torso, head, hand, nose]
    mesh = trimesh.util.concatenate(parts)
    tags = np.concatenate([np.full(len(p.faces), k) for k, p in enumerate(parts)])
    rgb = np.array([[0.8, 0.8, 0.8], [1, 0, 0], [0, 1, 0], [0, 0, 1]])[tags]
    img = render_mesh(mesh.vertices, mesh.faces, View.named("front"), size=128, colors=rgb)
    red = (img[..., 0] > 60) & (img[..., 1] < 20)
    green = (img[..., 1] > 60) & (img[..., 0] < 20)
    blue = (img[..., 2] > 60) & (img[..., 0] < 20)
    assert np.nonzero(red)[0].max() < 40  # head near the top rows
    torso_cols = np.nonzero(_fg(img) & ~red & ~green & ~blue)[1]
    assert np.nonzero(green)[1].min() > torso_cols.mean() + 20  # the body's left on the viewer's right
    assert blue.sum() > 10  # the front is towards the viewer
    back = render_mesh(mesh.vertices, mesh.faces, View.named("back"), size=128, colors=rgb)
    assert ((back[..., 2] > 60) & (back[..., 0] < 20)).sum() == 0


def test_torch_input_and_non_finite_vertices():
    import torch

    s = trimesh.creation.icosphere(subdivisions=2)
    ref = render_mesh(s.vertices, s.faces, size=32)
    np.testing.assert_array_equal(
        render_mesh(torch.from_numpy(s.vertices), torch.from_numpy(s.faces), size=32), ref)
    v = np.array(s.vertices)
    v[3] = np.nan
    with pytest.raises(NonFiniteError, match="vertices"):
        render_mesh(v, s.faces, size=32)


def test_back_faces_are_shaded():
    tri = np.array([[-1, -1, 0], [1, -1, 0], [0, 1, 0]], float)
    for faces in ([[0, 1, 2]], [[0, 2, 1]]):
        for view in ("front", "back"):
            img = render_mesh(tri, faces, View.named(view), size=32, smooth=False)
            c = img[16, 16]
            assert 150 < c[0] < 255  # lit, not black, not background


def test_vertex_colors_interpolate_and_bad_colors_fail():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(sphere.vertices)
    img = render_mesh(v, sphere.faces, size=64, colors=np.tile([0, 255, 0], (len(v), 1)).astype(np.uint8))
    fg = _fg(img)
    assert (img[fg][:, [0, 2]] == 0).all() and (img[fg][:, 1] > 0).all()
    grad = render_mesh(v, sphere.faces, size=64, colors=error_colors(v[:, 1] + 1, 2.0))
    assert grad[10, 32, 0] > grad[10, 32, 2] and grad[54, 32, 2] > grad[54, 32, 0]  # red top, blue bottom
    with pytest.raises(ShapeError, match="colors"):
        render_mesh(v, sphere.faces, size=16, colors=np.zeros((7, 3)))


def test_points_hidden_and_normal_shaded(rng):
    near = np.array([[0.0, 0.0, 1.0]])
    far = np.array([[0.0, 0.0, -1.0]])
    pts = np.concatenate([far, near, [[1.0, 1.0, 0.0], [-1.0, -1.0, 0.0]]])
    cols = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0], [0, 1, 0]], float)
    img = render_points(pts, colors=cols, size=32, radius=3)
    assert img[16, 16, 0] > 100 and img[16, 16, 2] == 0
    n = np.tile([0.0, 0.0, 1.0], (4, 1))
    lit = render_points(pts, n, size=32, radius=3)
    edge_on = render_points(pts, np.tile([1.0, 0.0, 0.0], (4, 1)), size=32, radius=3)
    assert lit[16, 16].mean() > edge_on[16, 16].mean()


def test_vertex_normals_of_sphere_point_outwards():
    s = trimesh.creation.icosphere(subdivisions=2)
    n = vertex_normals(np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64), method="faces")
    np.testing.assert_allclose((n * s.vertices).sum(1), 1.0, atol=0.02)


def test_error_colors():
    c = error_colors(np.array([0.0, 0.5, 1.0, 2.0, -1.0, np.nan]), 1.0)
    assert c.shape == (6, 3) and c.min() >= 0 and c.max() <= 1
    assert c[0, 2] > c[0, 0] and c[2, 0] > c[2, 2]  # blue at 0, red at vmax
    np.testing.assert_array_equal(c[3], c[2])  # clipped above
    np.testing.assert_array_equal(c[4], c[0])  # clipped below
    np.testing.assert_allclose(c[5], 0.5)  # NaN grey
    with pytest.raises(ShapeError, match="vmax"):
        error_colors([1.0], 0.0)
