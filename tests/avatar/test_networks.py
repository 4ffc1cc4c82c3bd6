"""U-Net, decoder and corrector shapes; published vs corrected wiring; pixel-aligned sampling."""

from __future__ import annotations

import pytest
import torch

from fite.avatar.decoder import Corrector, ShapeDecoder
from fite.avatar.unet import PoseUNet, sample_features, unet_depth
from fite.errors import ConfigError, ShapeError

ATOL_F32 = 1e-5  # float32 bilinear interpolation


def _count(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


@pytest.mark.parametrize("size,depth", [(32, 4), (64, 5), (128, 6)])
def test_unet_shapes_and_depth(size, depth):
    torch.manual_seed(0)
    net = PoseUNet(size, 6, nf=4)
    assert net.depth == depth == unet_depth(size)
    out = net(torch.randn(2, 3, size, size))
    assert out.shape == (2, 6, size, size) and out.dtype == torch.float32
    # The bottom is 2×2: run the down path only.
    h = torch.randn(2, 3, size, size)
    for d in net.downs:
        h = d(h)
    assert h.shape[-2:] == (2, 2)


def test_published_unet_256_shapes():
    net = PoseUNet(256, 16, nf=4, wiring="published")
    assert net.depth == 7
    assert net(torch.randn(1, 3, 256, 256)).shape == (1, 16, 256, 256)


@pytest.mark.parametrize("size", [128, 256])
def test_published_vs_corrected_parameter_counts(size):
    nf = 16
    pub = PoseUNet(size, 16, nf=nf, wiring="published")
    cor = PoseUNet(size, 16, nf=nf, wiring="corrected")
    # Only C5's input differs (12nf vs 8nf channels into a 3×3 conv to 2nf); upconv4 exists in both
    # (unused in the published net, method §4.4).
    assert _count(pub) - _count(cor) == (12 - 8) * nf * 2 * nf * 9
    assert pub.c5[2].in_channels == 192 and cor.c5[2].in_channels == 128
    assert pub.upconv4[1].in_channels == 256 and pub.upconv4[1].out_channels == 64


def test_published_wiring_reuses_upconv3_and_ignores_upconv4():
    torch.manual_seed(0)
    net = PoseUNet(128, 4, nf=4, wiring="published")
    out = net(torch.randn(2, 3, 128, 128)).sum()
    out.backward()
    assert all(p.grad is None for p in net.upconv4.parameters())
    assert net.inner[-1][1].weight.grad is not None


def test_published_wiring_needs_128():
    with pytest.raises(ConfigError, match="128"):
        PoseUNet(64, 4, nf=4, wiring="published")
    with pytest.raises(ConfigError, match="power of two"):
        PoseUNet(48, 4)


def test_unet_refuses_wrong_input():
    with pytest.raises(ShapeError, match="posmap"):
        PoseUNet(32, 4, nf=4)(torch.randn(1, 3, 64, 64))


def test_sample_features_reads_pixel_centres():
    H = W = 8
    fm = torch.arange(2 * H * W, dtype=torch.float32).reshape(1, 1, 2, H, W)
    r, c = torch.tensor([0, 3, 7]), torch.tensor([5, 0, 7])
    grid = torch.stack([(2 * c + 1) / W - 1, (2 * r + 1) / H - 1], dim=-1)[None, None]  # (1,1,3,2)
    out = sample_features(fm, grid.float())
    assert out.shape == (1, 2, 3)
    torch.testing.assert_close(out[0], fm[0, 0][:, r, c], atol=ATOL_F32, rtol=0)


def test_decoder_and_corrector_shapes():
    torch.manual_seed(0)
    dec = ShapeDecoder(131, 256)
    r, n = dec(torch.randn(50, 131))
    assert r.shape == (50, 3) and n.shape == (50, 3)
    linears = [m for m in dec.modules() if isinstance(m, torch.nn.Linear)]
    assert len(linears) == 5 + 3 + 3  # trunk L1–L5, two heads of L6–L8
    assert dec.l5[0].in_features == 131 + 256
    cor = Corrector(64, 64)
    assert cor(torch.randn(50, 64)).shape == (50, 3)
    with pytest.raises(ShapeError):
        dec(torch.randn(50, 130))
