"""The simulated scanner: occlusion, orientation of open sheets, closed single-component scans."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from fite.errors import ConfigError
from fite.geometry.mesh import boundary_edge_count, face_component_count
from fite.geometry.poisson import PoissonSettings
from fite.synth.scanner import ScannerSettings, scan_frame, scan_visible_surface, scanner_views

FAST = ScannerSettings(num_views=20, pixel_m=0.01, num_points=3000,
                       poisson=PoissonSettings(depth=6, num_threads=1))
CHORD_M = 0.005  # icosphere (subdivision 4, r ≤ 0.6) faces lie at most this far inside the sphere


def _sphere(r: float, subdivisions: int = 4) -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=r)
    return np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)


def _hemisphere(r: float) -> tuple[np.ndarray, np.ndarray]:
    """The upper half (y ≥ 0) of a sphere: an open sheet, faces outward."""
    v, f = _sphere(r)
    return v, f[v[f, 1].min(1) >= -1e-9]


def test_views_spread_over_the_zone():
    s = ScannerSettings(num_views=30, min_elevation_deg=-45, max_elevation_deg=80)
    views = scanner_views(s)
    el = np.array([v.elevation_deg for v in views])
    az = np.array([v.azimuth_deg for v in views])
    assert len(views) == 30
    assert el.min() >= -45 and el.max() <= 80 and el.min() < -30 and el.max() > 65
    assert len(np.unique(np.floor(az / 45))) == 8  # every octant of azimuths has a camera


def test_visible_points_lie_on_the_sphere_and_face_out():
    v, f = _sphere(0.5)
    p, n = scan_visible_surface([(v, f)], FAST, 0)
    r = np.linalg.norm(p, axis=1)
    assert p.shape == n.shape and p.dtype == np.float64
    assert np.all(np.abs(r - 0.5) < CHORD_M)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.all((n * p).sum(1) / r > 0.9)
    # Coverage: every part of the sphere a camera can see (below −45° nothing looks up) has points.
    seen = v[v[:, 1] > -0.2]
    d = np.linalg.norm(seen[:, None] - p[None, ::7], axis=2).min(1)
    assert d.max() < 0.06


@pytest.mark.parametrize("covers", [[False, False], None])
def test_inner_sphere_is_never_seen(covers):
    inner, outer = _sphere(0.3, 3), _sphere(0.5)
    p, _ = scan_visible_surface([inner, outer], FAST, 1, covers=covers)
    assert len(p) > 1000
    assert np.linalg.norm(p, axis=1).min() > 0.5 - CHORD_M


def test_skin_inside_clothes_is_dropped():
    """A body part sticking out of the hem is kept; one seen through the hem opening, inside, is not."""
    body = _sphere(0.3, 3)
    body = (body[0] + [0, 0.1, 0], body[1])  # its lower part (y < 0) hangs out under the sheet
    sheet = _hemisphere(0.6)
    p, _ = scan_visible_surface([body, sheet], FAST, 2)
    on_body = np.abs(np.linalg.norm(p - [0, 0.1, 0], axis=1) - 0.3) < CHORD_M
    assert on_body.any()
    # Only what is out of, or near, the hem's plane (y = 0; winding ≈ 0.5 there, 0.6 is the threshold).
    assert p[on_body, 1].max() < 0.15
    p_all, _ = scan_visible_surface([body, sheet], FAST, 2, covers=[False, False])
    on_body_all = np.abs(np.linalg.norm(p_all - [0, 0.1, 0], axis=1) - 0.3) < CHORD_M
    assert p_all[on_body_all, 1].max() > 0.25  # seen from below through the opening without the filter


def test_open_sheet_normals_face_outward():
    sheet, ball = _hemisphere(0.6), _sphere(0.4)
    p, n = scan_visible_surface([ball, sheet], FAST, 3)
    outward = (n * p).sum(1) / np.linalg.norm(p, axis=1)
    assert np.all(outward > 0.5)
    # 'flip' keeps the sheet's inside (seen from below) with normals towards those cameras: inward.
    s = ScannerSettings(**{**FAST.__dict__, "back_faces": "flip"})
    p2, n2 = scan_visible_surface([ball, sheet], s, 3, covers=[False, False])
    r2 = np.linalg.norm(p2, axis=1)
    inside_sheet = (np.abs(r2 - 0.6) < CHORD_M) & ((n2 * p2).sum(1) / r2 < -0.5)
    assert inside_sheet.sum() > 50


def test_scan_frame_is_closed_one_component():
    sheet, ball = _hemisphere(0.6), _sphere(0.4)
    res = scan_frame([ball, sheet], FAST, 4)
    assert res.scan_v.dtype == np.float64 and res.scan_f.dtype == np.int64
    assert res.scan_pc.shape == (FAST.num_points, 3) and res.scan_pc.dtype == np.float32
    assert np.allclose(np.linalg.norm(res.scan_n, axis=1), 1.0, atol=1e-5)
    assert boundary_edge_count(res.scan_f) == 0
    assert face_component_count(len(res.scan_v), res.scan_f) == 1
    assert set(res.timings) == {"ray_casting", "poisson", "sampling"}
    again = scan_frame([ball, sheet], FAST, 4)
    assert np.array_equal(res.scan_pc, again.scan_pc)  # seeded


def test_bad_settings_are_config_errors():
    with pytest.raises(ConfigError, match="elevations"):
        ScannerSettings(min_elevation_deg=50, max_elevation_deg=10).validate()
    with pytest.raises(ConfigError, match="back_faces"):
        ScannerSettings(back_faces="keep").validate()
