"""Views and framing: axis conventions of the canonical frame, orthonormality, shared framing."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fite.errors import ConfigError
from fite.viz.camera import Framing, View, frame_views, parse_views, project

ATOL = 1e-12  # float64 trigonometry

X, Y, Z = np.eye(3)


def test_front_view_is_identity():
    np.testing.assert_allclose(View.named("front").rotation(), np.eye(3), atol=ATOL)


@pytest.mark.parametrize(("name", "world", "view"), [
    ("back", Z, -Z),          # the body's front points away from a camera behind it
    ("back", X, -X),          # ... and its left is on the picture's left
    ("side", X, Z),           # side = camera on +X, the body's left faces the camera
    ("side", Z, -X),          # ... and the body's front points to the picture's left
    ("right", X, -Z),
    ("top", Y, Z),            # from above, up points to the camera
    ("front", Y, Y),
])
def test_named_view_axes(name, world, view):
    np.testing.assert_allclose(View.named(name).to_view(world), view, atol=ATOL)


def test_roll_turns_picture_counter_clockwise():
    np.testing.assert_allclose(View(0.0, 0.0, 90.0).to_view(X), Y, atol=ATOL)


@settings(max_examples=50, deadline=None)
@given(*(st.floats(-lim, lim, allow_subnormal=False) for lim in (360, 89, 180)))  # conftest flushes denormals
def test_rotation_is_proper(az, el, roll):
    R = View(az, el, roll).rotation()
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    # The back axis points from the origin to the camera: azimuth about +Y, then elevation.
    a, e = np.radians(az), np.radians(el)
    np.testing.assert_allclose(R[2], [np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)], atol=1e-12)


def test_unknown_view_and_azimuth_number():
    with pytest.raises(ConfigError, match="'sideways'"):
        View.named("sideways")
    assert View.named("30").azimuth_deg == 30.0
    assert [v.name for v in parse_views("front, side,back")] == ["front", "side", "back"]
    with pytest.raises(ConfigError):
        parse_views(" , ")


def test_project_centre_and_orientation():
    fr = Framing(np.array([1.0, 2.0, 3.0]), 100.0)
    uvz = project(np.array([[1.0, 2.0, 3.0], [1.1, 2.0, 3.0], [1.0, 2.1, 3.0], [1.0, 2.0, 3.5]]),
                  View(), fr, (40, 60))
    np.testing.assert_allclose(uvz[0], [30.0, 20.0, 0.0], atol=ATOL)
    np.testing.assert_allclose(uvz[1], [40.0, 20.0, 0.0], atol=1e-9)   # +X to the right
    np.testing.assert_allclose(uvz[2], [30.0, 10.0, 0.0], atol=1e-9)   # +Y up (smaller row)
    assert uvz[3, 2] == pytest.approx(-0.5)                            # nearer → smaller depth


def test_frame_views_fits_every_item_and_view(rng):
    items = [rng.normal(size=(50, 3)) * [0.3, 0.9, 0.2] + [0.5 * k, 0, 0] for k in range(4)]
    views = [View.named(n) for n in ("front", "side", "three_quarter")]
    size, margin = (120, 80), 0.1
    fr = frame_views(items, views, size, margin)
    tight = False
    for view in views:
        for p in items:
            uv = project(p, view, fr, size)[:, :2]
            assert (uv[:, 0] >= margin * 80 - 1e-9).all() and (uv[:, 0] <= (1 - margin) * 80 + 1e-9).all()
            assert (uv[:, 1] >= margin * 120 - 1e-9).all() and (uv[:, 1] <= (1 - margin) * 120 + 1e-9).all()
            tight |= np.isclose(uv, [margin * 80, margin * 120]).any() or np.isclose(
                uv, [(1 - margin) * 80, (1 - margin) * 120]).any()
    assert tight, "the scale should be the largest that fits"
    # One item alone gets a larger scale than the sheet's shared framing.
    assert frame_views(items[0], views, size, margin).pixels_per_metre > fr.pixels_per_metre
