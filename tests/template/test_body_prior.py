"""The body prior of the canonical occupancy: its distance grid, its interpolation and the network's start."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

from fite import testing
from fite.errors import ConfigError
from fite.template.body_prior import BodyPrior, body_distance_grid
from fite.template.network import OccupancyNetwork
from fite.testing import template_config, write_template_subject

HALF = np.array([0.3, 0.2, 0.1])  # a box of these half-extents, centred at the origin


def _box_sdf(q: np.ndarray) -> np.ndarray:
    """Exact signed distance to the box, positive inside (analytic)."""
    d = np.abs(q) - HALF
    outside = np.linalg.norm(np.maximum(d, 0.0), axis=1)
    return np.where(d.max(1) > 0, -outside, -d.max(1))


def _box() -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.box(extents=2 * HALF)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_distance_grid_equals_the_analytic_box_distance_at_every_grid_point():
    """The banded grid (exact near the surface, sign from a coarse grid elsewhere) equals the box's
    analytic distance clamped to the band, at all 33³ points, inside and outside."""
    v, f = _box()
    lower, side, R, band = np.full(3, -0.5), 1.0, 32, 0.04
    g = body_distance_grid(v, f, lower, side, R, band)
    ax = np.arange(R + 1)
    q = lower + np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3) * (side / R)
    ref = np.clip(_box_sdf(q), -band, band).reshape(g.shape)
    assert g.dtype == np.float32 and g.shape == (R + 1,) * 3
    np.testing.assert_allclose(g, ref, atol=1e-6)
    assert (g == band).sum() > 0 and (g == -band).sum() > 0  # both clamps are reached


def test_an_open_mesh_gets_its_sign_from_the_winding_number():
    """One face of the box removed: the mesh is open, and the winding number still gives every grid
    point farther than 1 cm from the box the box's sign (the distance changes near the hole)."""
    from fite.template.body_prior import _is_closed

    v, f = _box()
    assert _is_closed(f) and not _is_closed(f[1:])
    lower, side, R, band = np.full(3, -0.5), 1.0, 16, 0.04
    g = body_distance_grid(v, f[1:], lower, side, R, band).reshape(-1)
    ax = np.arange(R + 1)
    ref = _box_sdf(lower + np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3) * (side / R))
    far = np.abs(ref) > 0.01
    assert far.sum() > 4000 and (np.sign(g[far]) == np.sign(ref[far])).all()


def test_prior_reads_the_grid_at_its_points_and_interpolates_a_linear_field_exactly():
    """At grid points the prior is scale × the grid's value; between them, trilinear interpolation
    reproduces a linear field exactly (which pins the (x, y, z) → (W, H, D) axis order)."""
    R, side, scale = 8, 2.0, 50.0
    ax = np.linspace(-1.0, 1.0, R + 1)
    X, Y, Z = np.meshgrid(ax, ax, ax, indexing="ij")
    grid = 0.1 * X - 0.2 * Y + 0.3 * Z + 0.05
    prior = BodyPrior(grid, side, scale)
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.99, 0.99, (500, 3))
    got = prior(torch.from_numpy(x).float()).numpy()
    np.testing.assert_allclose(got, scale * (0.1 * x[:, 0] - 0.2 * x[:, 1] + 0.3 * x[:, 2] + 0.05), atol=1e-4)
    i = rng.integers(0, R + 1, (50, 3))
    at = torch.from_numpy(ax[i]).float()
    np.testing.assert_allclose(prior(at).numpy(), scale * grid[i[:, 0], i[:, 1], i[:, 2]], atol=1e-4)


def test_network_with_a_prior_starts_as_the_body():
    """With the prior the network's own output starts near zero, so the initial level set is the box:
    every point more than 1 cm from its surface is classified as the box says."""
    v, f = _box()
    side = 1.0
    centre = torch.zeros(3)
    cfg = template_config(width=32, depth=3, skip_layer=1, body_prior=200.0, body_prior_band=0.03,
                          body_prior_resolution=32, logit_scale=100.0)
    prior = BodyPrior.of_body(v, f, centre, side, scale=cfg.body_prior, band=cfg.body_prior_band,
                              resolution=cfg.body_prior_resolution)
    torch.manual_seed(0)
    net = OccupancyNetwork(24, cfg, centre=centre, side=side, prior=prior)
    q = np.random.default_rng(1).uniform(-0.45, 0.45, (4000, 3))
    sd = _box_sdf(q)
    q = q[np.abs(sd) > 0.01]
    with torch.no_grad():
        logit = net(torch.from_numpy(q).float()[None], torch.zeros(1, net.cond_dim))[0].numpy()
    assert ((logit > 0) == (_box_sdf(q) > 0)).all()
    with pytest.raises(ValueError, match="needs the prior"):
        OccupancyNetwork(24, cfg, centre=centre, side=side)


def test_prior_settings_are_validated():
    for bad in ({"body_prior": -1.0}, {"body_prior": 100.0, "body_prior_band": 0.0},
                {"body_prior": 100.0, "body_prior_resolution": 30}, {"body_prior": 100.0, "init": "body"}):
        with pytest.raises(ConfigError, match="template.body_prior"):
            template_config(**bad).validate()


def test_template_with_a_body_prior_end_to_end(tmp_path, tiny):
    """``--set body_prior=…``: the template is trained through the prior, written with its settings,
    and is a closed mesh around the body's centre."""
    import argparse

    from fite.template.commands import add_arguments, run

    subject = write_template_subject(tmp_path / "subj", tiny)
    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true", default=True)
    add_arguments(p)
    argv = [str(subject), "--config", testing.config_file("template"), "--set", "body_prior=200",
            "--set", "logit_scale=100", "--set", "body_prior_resolution=32", "--steps", "30"]
    assert run(p.parse_args(argv)) == 0
    z = np.load(subject / "fite" / "template.npz")
    settings = json.loads(str(z["settings"]))
    assert settings["body_prior"] == 200 and settings["body_prior_resolution"] == 32
    import igl

    from fite.skinning import load_skinning_field

    cp = load_skinning_field(subject / "fite" / "skinning.npz", body=tiny).canonical_pose.double()
    v, f = tiny.posed_vertices(cp).detach().numpy(), tiny.faces.numpy()
    tv = z["verts_mesh"]
    assert np.isfinite(tv).all() and len(z["faces_mesh"]) > 100
    # 30 steps leave the body's start nearly unchanged: the template lies on the body's surface
    d = np.sqrt(igl.point_mesh_squared_distance(tv, v, f)[0])
    cell = float(np.ptp(v, axis=0).max()) / 16
    assert np.median(d) < 0.005 and d.max() < cell, (np.median(d), d.max(), cell)
