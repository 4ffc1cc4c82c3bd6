"""Stage-1 options for short runs: the sine/cosine input encoding and the start from the minimal body."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fite.geometry.occupancy import OccupancyQuery
from fite.template.body_init import body_samples, fit_body
from fite.template.network import OccupancyNetwork
from fite.testing import template_config


def test_fourier_network_starts_as_the_plain_sphere():
    """With the sine columns of the first layer at zero, the field is the xyz network's sphere: the
    same logits as a plain network given the same xyz weights."""
    cfg = template_config(width=32, depth=3, skip_layer=1, encoding="fourier", fourier_octaves=4)
    torch.manual_seed(0)
    net = OccupancyNetwork(24, cfg, side=2.0)
    plain = OccupancyNetwork(24, template_config(width=32, depth=3, skip_layer=1), side=2.0)
    with torch.no_grad():
        for a, b in zip(plain.layers, net.layers, strict=True):
            w = b.parametrizations.weight.original1
            a.parametrizations.weight.original0.copy_(b.parametrizations.weight.original0)
            a.parametrizations.weight.original1.copy_(w[:, :3] if a is plain.layers[0] else w)
            a.bias.copy_(b.bias)
    x = torch.randn(1, 500, 3) * 0.8
    cond = torch.zeros(1, 69)
    assert net.layers[0].weight.shape[1] == 3 + 6 * 4
    torch.testing.assert_close(net(x, cond), plain(x, cond), atol=1e-5, rtol=0)
    r = x.norm(dim=-1)
    inside = net(x, cond) > 0
    assert bool(inside[r < 0.5].all()) and not bool(inside[r > 2.0].any())


def _limbs(p: torch.Tensor) -> torch.Tensor:
    """Inside three bars of 20 cm square section (a crude pair of legs and a hip)."""
    w = 0.1
    legs = (p[..., 1].abs() < 0.6) & ((p[..., 0].abs() - 0.3).abs() < w) & (p[..., 2].abs() < w)
    hip = (p[..., 1].abs() < w) & (p[..., 0].abs() < 0.5) & (p[..., 2].abs() < w)
    return legs | hip


def test_fourier_network_fits_thin_limbs_faster_than_the_plain_mlp():
    """150 Adam steps of BCE from the sphere: the sine/cosine encoding reaches the limbs (IoU > 0.8)
    where the plain MLP of the same size has barely left the sphere."""
    cond = torch.zeros(1, 69)
    box = torch.tensor([0.8, 0.8, 0.3])

    def fit(cfg) -> float:
        torch.manual_seed(1)
        net = OccupancyNetwork(24, cfg, side=2.0)
        opt = torch.optim.Adam(net.parameters(), lr=1e-2)
        g = torch.Generator().manual_seed(2)
        for _ in range(150):
            p = (torch.rand(1, 2000, 3, generator=g) * 2 - 1) * box
            loss = torch.nn.functional.binary_cross_entropy_with_logits(net(p, cond), _limbs(p).float())
            opt.zero_grad()
            loss.backward()
            opt.step()
        p = (torch.rand(1, 20000, 3, generator=torch.Generator().manual_seed(3)) * 2 - 1) * box
        label, pred = _limbs(p), net(p, cond) > 0
        return float((pred & label).sum() / (pred | label).sum())

    four = fit(template_config(width=32, depth=2, skip_layer=1, encoding="fourier", fourier_octaves=6))
    plain = fit(template_config(width=32, depth=2, skip_layer=1))
    assert four > 0.8 and plain < 0.5, (four, plain)


def test_body_samples_are_labelled_by_the_winding_number_and_sit_near_the_body(smpl_like):
    body = smpl_like
    cp = torch.zeros(body.num_joints, 3, dtype=torch.float64)
    cfg = template_config(init_pool=9000)
    lower, side = np.array([-1.0, -1.2, -1.0]), 2.2
    s = body_samples(body, cp, lower, side, cfg, seed=0)
    assert s.x_c.shape == (9000, 3) and s.label.shape == (9000,)
    v = body.posed_vertices(cp).detach().numpy()
    truth = OccupancyQuery(v, body.faces.numpy()).inside(s.x_c.double().numpy())
    np.testing.assert_array_equal(s.label.numpy() > 0.5, truth)
    uniform = s.x_c[8000:].double().numpy()
    assert (uniform >= lower).all() and (uniform <= lower + side).all()
    from fite.geometry.knn import nearest

    d_near, _ = nearest(s.x_c[:8000].double().numpy(), v)
    d_uniform, _ = nearest(uniform, v)
    assert np.median(d_near) < 0.25 * np.median(d_uniform)
    assert 0.2 < float(s.label[:8000].mean()) < 0.8  # near points straddle the surface


def test_fit_body_turns_the_sphere_into_the_body(smpl_like):
    """After the fit, held-out points (another seed) are classified like the body's winding number far
    better than by the initial sphere."""
    body = smpl_like
    cp = torch.zeros(body.num_joints, 3, dtype=torch.float64)
    v = body.posed_vertices(cp).detach().numpy()
    centre = torch.from_numpy((v.min(0) + v.max(0)) / 2).float()
    side = float(1.1 * (v.max(0) - v.min(0)).max())
    lower = centre.numpy() - side / 2
    cfg = template_config(width=64, depth=4, skip_layer=2, encoding="fourier", init="body", init_steps=200,
                          init_points=2048, init_pool=18000, lr=2e-3)
    torch.manual_seed(0)
    net = OccupancyNetwork(body.num_joints, cfg, centre=centre, side=side)
    train = body_samples(body, cp, lower, side, cfg, seed=1)
    test = body_samples(body, cp, lower, side, cfg, seed=2)
    cond = torch.zeros(1, net.cond_dim)

    def accuracy() -> float:
        with torch.no_grad():
            logit = net.flat(test.x_c, cond, torch.zeros(len(test.x_c), dtype=torch.long))
        return float(((logit > 0).float() == test.label).float().mean())

    before = accuracy()
    bce = fit_body(net, train, cond, cfg, generator=torch.Generator().manual_seed(0))
    after = accuracy()
    assert np.isfinite(bce) and after > 0.85 and after > before + 0.2, (before, after)


def test_init_and_encoding_settings_are_validated():
    from fite.errors import ConfigError

    with pytest.raises(ConfigError, match="init"):
        template_config(init="smpl")
    with pytest.raises(ConfigError, match="fourier_octaves"):
        template_config(encoding="fourier", fourier_octaves=0)


def test_fourier_octaves_fade_in_coarse_to_fine():
    cfg = template_config(width=16, depth=2, skip_layer=1, encoding="fourier", fourier_octaves=4)
    net = OccupancyNetwork(24, cfg, side=2.0)
    expect = {0.0: [0, 0, 0, 0], 0.125: [0.5, 0, 0, 0], 0.5: [1, 1, 0, 0], 0.625: [1, 1, 0.5, 0], 1.0: [1, 1, 1, 1]}
    for progress, w in expect.items():
        net.fourier_progress = progress
        torch.testing.assert_close(net.octave_weights(), torch.tensor(w, dtype=torch.float32), atol=1e-6, rtol=0)
    net.fourier_progress = 0.0  # no octave on: the field depends on xyz alone, as the plain network's
    x = torch.randn(1, 50, 3)
    with torch.no_grad():
        net.layers[0].parametrizations.weight.original1[:, 3:] = 1.0
        off = net(x, torch.zeros(1, 69))
        net.fourier_progress = 1.0
        on = net(x, torch.zeros(1, 69))
    assert not torch.allclose(off, on)
    net.fourier_progress = 0.0
    torch.testing.assert_close(net(x, torch.zeros(1, 69)).detach(), off)
