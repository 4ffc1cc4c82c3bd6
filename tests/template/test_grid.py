"""The multi-resolution grid encoding of the stage-1 network (``encoding="grid"``)."""

from __future__ import annotations

import pytest
import torch

from fite.template.grid import GridEncoding, level_resolutions
from fite.template.network import OccupancyNetwork, make_optimiser
from fite.testing import template_config


def test_level_resolutions_are_geometric_and_end_at_the_finest():
    assert level_resolutions(4, 16, 128) == [16, 32, 64, 128]
    assert level_resolutions(1, 16, 96) == [96]
    assert level_resolutions(3, 10, 90) == [10, 30, 90]


def test_trilinear_interpolation_reproduces_a_linear_field_and_clamps_outside():
    """Trilinear interpolation is exact for a linear function of the grid point's position; outside
    the cube the border value is read (grid_sample's (x, y, z) → (W, H, D) order checked too)."""
    side, r = 2.0, 9
    enc = GridEncoding(1, 1, r, r, side)
    axis = torch.linspace(-side / 2, side / 2, r)
    z, y, x = torch.meshgrid(axis, axis, axis, indexing="ij")  # grid layout (D, H, W) = (z, y, x)
    a = torch.tensor([0.3, -1.2, 2.5])
    with torch.no_grad():
        enc.grids[0][0, 0] = a[0] * x + a[1] * y + a[2] * z + 0.1
    p = (torch.rand(1000, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1) * (side / 2)
    torch.testing.assert_close(enc(p)[:, 0], p @ a + 0.1, atol=1e-5, rtol=0)
    far = torch.tensor([[5.0, 0.0, 0.0], [0.0, 0.0, -7.0]])
    torch.testing.assert_close(enc(far)[:, 0], torch.stack([a[0] * 1.0 + 0.1, a[2] * -1.0 + 0.1]), atol=1e-5,
                               rtol=0)


def test_encoding_shape_and_gradient_reach_only_nearby_grid_points():
    enc = GridEncoding(3, 2, 4, 16, 2.0, generator=torch.Generator().manual_seed(0))
    x = torch.zeros(2, 5, 3)
    out = enc(x)
    assert out.shape == (2, 5, 6) and enc.out_dim == 6
    out.sum().backward()
    g = enc.grids[2].grad[0, 0]
    assert int((g != 0).sum()) == 8  # the 8 corners of the cell around the origin
    with pytest.raises(ValueError, match="side"):
        GridEncoding(1, 1, 4, 4, float("nan"))


def test_grid_network_starts_as_the_sphere_and_fits_a_box_fast():
    """The geometric init stays a sphere with the grid's near-zero features; and within 100 Adam
    steps the grid network fits a box's occupancy that the plain MLP of the same width has not."""
    torch.manual_seed(0)
    cfg = template_config(width=32, depth=2, skip_layer=1, encoding="grid", grid_levels=3, grid_features=2,
                 grid_base_resolution=8, grid_max_resolution=32)
    net = OccupancyNetwork(24, cfg, side=2.0)
    x = torch.randn(1, 400, 3) * 0.8
    cond = torch.zeros(1, 69)
    r = x.norm(dim=-1)
    inside = net(x, cond) > 0
    assert bool(inside[r < 0.5].all()) and not bool(inside[r > 2.0].any())

    def fit(cfg) -> float:
        torch.manual_seed(1)
        net = OccupancyNetwork(24, cfg, side=2.0)
        opt = make_optimiser(net, cfg)
        g = torch.Generator().manual_seed(2)
        for _ in range(100):
            p = torch.rand(1, 2000, 3, generator=g) * 2 - 1
            label = (p.abs() < torch.tensor([0.6, 0.25, 0.4])).all(-1).float()
            loss = torch.nn.functional.binary_cross_entropy_with_logits(net(p, cond), label)
            opt.zero_grad()
            loss.backward()
            opt.step()
        p = torch.rand(1, 20000, 3, generator=torch.Generator().manual_seed(3)) * 2 - 1
        label = (p.abs() < torch.tensor([0.6, 0.25, 0.4])).all(-1)
        return float(((net(p, cond) > 0) == label).float().mean())

    grid_acc = fit(cfg)
    mlp_acc = fit(template_config(width=32, depth=2, skip_layer=1))
    assert grid_acc > 0.96 and grid_acc > mlp_acc + 0.02, (grid_acc, mlp_acc)


def test_grid_settings_are_validated():
    from fite.errors import ConfigError

    with pytest.raises(ConfigError, match="encoding"):
        template_config(encoding="hash")
    with pytest.raises(ConfigError, match="grid"):
        template_config(encoding="grid", grid_base_resolution=64, grid_max_resolution=32)
