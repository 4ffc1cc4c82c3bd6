"""Pose U-Nets, one per posmap view, and pixel-aligned feature sampling (method §4.4).

A U-Net maps a (3, H, W) posmap to (C, H, W) pose features. Its depth follows the posmap size so that
the bottom is 2×2 (the published 256² net has 7 down blocks): ``D = log2(H) − 1`` down blocks with
widths nf·(1, 2, 4, 8, 8, …), ``D − 4`` inner up blocks at 8·nf (up-op ``up_mode``), one up block to
4·nf (POP's ``upconv4``), then three bilinear-upsample blocks C5–C7 (always ``upsample``).

``wiring="corrected"`` (default) is POP's fixed net: ``upconv4`` (16nf → 4nf) feeds C5 with 8·nf
channels. ``wiring="published"`` is the pre-fix net that FITE's checkpoints need: the last inner up
block is applied a second time in place of ``upconv4`` (weights and BN statistics shared), so C5 gets
8nf + 4nf = 12·nf channels; ``upconv4`` is still constructed and never used (method §4.4, §6.1.4).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fite._util.checks import check_shape
from fite.errors import ConfigError

__all__ = ["PoseUNet", "unet_depth", "sample_features"]


def unet_depth(size: int) -> int:
    """Down blocks for an H = W = size posmap: the bottom is 2×2 (7 at 256², 6 at 128²)."""
    depth = int(round(math.log2(size))) - 1
    if size < 32 or 2 ** (depth + 1) != size:
        raise ConfigError(f"posmap size {size}: expected a power of two ≥ 32")
    return depth


def _down(c_in: int, c_out: int, *, act: bool, bn: bool) -> nn.Sequential:
    layers: list[nn.Module] = [nn.LeakyReLU(0.2)] if act else []
    layers.append(nn.Conv2d(c_in, c_out, 4, stride=2, padding=1, bias=False))
    if bn:
        layers.append(nn.BatchNorm2d(c_out, affine=False))
    return nn.Sequential(*layers)


def _up(c_in: int, c_out: int, *, mode: str, bn: bool, dropout: bool) -> nn.Sequential:
    layers: list[nn.Module] = [nn.ReLU()]
    if mode == "upconv":
        layers.append(nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1, bias=False))
    else:
        layers += [nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
                   nn.Conv2d(c_in, c_out, 3, padding=1, bias=True)]
    if bn:
        layers.append(nn.BatchNorm2d(c_out, affine=False))
    if dropout:
        layers.append(nn.Dropout(0.5))
    return nn.Sequential(*layers)


class PoseUNet(nn.Module):
    """One view's U-Net (POP's ``UnetNoCond7DS`` family, generalised in depth).

    Args:
        size: posmap height = width (a power of two ≥ 32).
        out_channels: feature channels (published 16 per view).
        nf: base width (published 16).
        up_mode: ``upconv`` or ``upsample`` for the inner up blocks.
        wiring: ``corrected`` or ``published`` (see the module docstring; published needs size ≥ 128).
        use_dropout: Dropout(0.5) after the BN of the inner up blocks.
    """

    def __init__(self, size: int, out_channels: int = 16, *, nf: int = 16, up_mode: str = "upconv",
                 wiring: str = "corrected", use_dropout: bool = False) -> None:
        super().__init__()
        depth = unet_depth(size)
        if wiring not in ("corrected", "published"):
            raise ConfigError(f"unet wiring {wiring!r}: expected 'corrected' or 'published'")
        if wiring == "published" and depth < 6:
            raise ConfigError(f"unet wiring 'published' needs posmaps ≥ 128² (got {size}²)")
        self.size, self.depth, self.wiring = size, depth, wiring
        widths = [nf * min(2**i, 8) for i in range(depth)]  # d1 … dD
        self.downs = nn.ModuleList(
            _down(3 if i == 0 else widths[i - 1], widths[i], act=i > 0, bn=0 < i < depth - 1)
            for i in range(depth)
        )
        # Inner up blocks: bottom (8nf) then 16nf inputs, 8nf outputs, each ⊕ d_{D-1} … d4.
        self.inner = nn.ModuleList(
            _up(widths[-1] if i == 0 else 16 * nf, 8 * nf, mode=up_mode, bn=True, dropout=use_dropout)
            for i in range(depth - 4)
        )
        c4_in = 16 * nf if depth > 4 else 8 * nf
        self.upconv4 = _up(c4_in, 4 * nf, mode=up_mode, bn=True, dropout=use_dropout)
        c5_in = 12 * nf if wiring == "published" else 8 * nf  # ⊕ d3 (4nf)
        self.c5 = _up(c5_in, 2 * nf, mode="upsample", bn=True, dropout=False)  # ⊕ d2 → 4nf
        self.c6 = _up(4 * nf, nf, mode="upsample", bn=True, dropout=False)  # ⊕ d1 → 2nf
        self.c7 = _up(2 * nf, out_channels, mode="upsample", bn=False, dropout=False)
        self.out_channels = out_channels

    def forward(self, posmap: Tensor) -> Tensor:
        """(B, 3, H, W) posmaps → (B, out_channels, H, W) pose features (no final activation)."""
        check_shape("posmap", posmap, f"B 3 {self.size} {self.size}", where="PoseUNet", kind="float")
        skips = []
        h = posmap
        for down in self.downs:
            h = down(h)
            skips.append(h)  # d1 … dD
        h = skips[-1]
        for i, up in enumerate(self.inner):
            h = torch.cat([up(h), skips[-2 - i]], dim=1)  # (B, 16nf, …) ⊕ d_{D-1-i}
        if self.wiring == "published":
            # Deviation kept only on request (method §4.4): the last inner block again, not upconv4.
            h = torch.cat([self.inner[-1](h), skips[2]], dim=1)  # (B, 12nf, H/8, W/8)
        else:
            h = torch.cat([self.upconv4(h), skips[2]], dim=1)  # (B, 8nf, H/8, W/8)
        h = torch.cat([self.c5(h), skips[1]], dim=1)  # (B, 4nf, H/4, W/4)
        h = torch.cat([self.c6(h), skips[0]], dim=1)  # (B, 2nf, H/2, W/2)
        return self.c7(h)  # (B, C, H, W)


def sample_features(featmaps: Tensor, grid: Tensor) -> Tensor:
    """Bilinear pixel-aligned features at projected points (method §4.4 feature sampling).

    ``grid_sample`` with bilinear interpolation, zero padding and ``align_corners=False``; there is no
    visibility test (method §4.3).

    Args:
        featmaps: (B, K, C, H, W) float per-view feature maps.
        grid: (B, K, N, 2) float grid coordinates of the points in each view (x → column, y → row,
            −1 = left / top edge), from ``PosmapTemplate.project``.

    Returns:
        (B, K·C, N) features, the views concatenated in order.
    """
    dims = check_shape("featmaps", featmaps, "B K C H W", where="sample_features", kind="float")
    check_shape("grid", grid, "B K N 2", dims=dims, where="sample_features", kind="float")
    B, K, C, H, W = featmaps.shape
    N = grid.shape[2]
    out = F.grid_sample(featmaps.reshape(B * K, C, H, W), grid.reshape(B * K, N, 1, 2),
                        mode="bilinear", padding_mode="zeros", align_corners=False)  # (BK, C, N, 1)
    return out.reshape(B, K * C, N)
