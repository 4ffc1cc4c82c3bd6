"""The shape decoder D and the template corrector C (method §4.4), both per-point MLPs.

Every published layer is a ``Conv1d`` with kernel 1, i.e. the same linear map at every point, with
``BatchNorm1d`` over batch × points. Here points are flattened to rows, (B·N, C), so each layer is one
``nn.Linear`` GEMM (faster on a CPU than a k=1 convolution) and ``BatchNorm1d`` sees the same B·N
samples per channel as the published (B, C, N) layout: the statistics are identical.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from fite._util.checks import check_shape

__all__ = ["ShapeDecoder", "Corrector"]


def _block(c_in: int, c_out: int) -> nn.Sequential:
    """Linear → BatchNorm1d (affine, default momentum) → Softplus(β = 1)."""
    return nn.Sequential(nn.Linear(c_in, c_out), nn.BatchNorm1d(c_out), nn.Softplus())


class ShapeDecoder(nn.Module):
    """Decoder D: [pose feats; geometric feats; xyz] → residual r and normal n (method §4.4).

    Layers: L1–L4 (in → h → h → h → h), L5 on concat(x, h4), then two heads of two hidden layers
    and a linear 3-vector each (8 layers on each path).

    Args:
        in_channels: c_pose + c_geom + 3 (published 131).
        hidden: width (published 256).
    """

    def __init__(self, in_channels: int, hidden: int = 256) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.trunk = nn.Sequential(
            _block(in_channels, hidden), _block(hidden, hidden), _block(hidden, hidden),
            _block(hidden, hidden),
        )
        self.l5 = _block(in_channels + hidden, hidden)
        self.residual_head = nn.Sequential(_block(hidden, hidden), _block(hidden, hidden),
                                           nn.Linear(hidden, 3))
        self.normal_head = nn.Sequential(_block(hidden, hidden), _block(hidden, hidden),
                                         nn.Linear(hidden, 3))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(M, in_channels) rows (M = B·N points) → residual (M, 3), unnormalised normal (M, 3)."""
        check_shape("x", x, f"M {self.in_channels}", where="ShapeDecoder", kind="float")
        h = self.trunk(x)
        h = self.l5(torch.cat([x, h], dim=1))  # (M, hidden)
        return self.residual_head(h), self.normal_head(h)


class Corrector(nn.Module):
    """Template corrector C: geometric feats → canonical offset, no pose input (method §4.4).

    Three (Linear → BN → Softplus) blocks then a linear 3-vector; BN is over batch × points.

    Args:
        in_channels: c_geom (published 64).
        hidden: width (published 64).
    """

    def __init__(self, in_channels: int, hidden: int = 64) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.net = nn.Sequential(_block(in_channels, hidden), _block(hidden, hidden),
                                 _block(hidden, hidden), nn.Linear(hidden, 3))

    def forward(self, g: Tensor) -> Tensor:
        """(M, c_geom) feature rows → (M, 3) unscaled offsets."""
        check_shape("g", g, f"M {self.in_channels}", where="Corrector", kind="float")
        return self.net(g)
