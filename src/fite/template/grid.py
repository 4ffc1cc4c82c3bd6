"""A multi-resolution dense feature grid over the canonical cube (the idea behind instant-NGP's
encodings and Fast-SNARF's voxel fields, in plain torch), for the ``encoding="grid"`` option of the
stage-1 network.

Each level is a dense ``(F, R, R, R)`` grid of learnt features; a point's encoding is the trilinear
interpolation of every level at it (``torch.nn.functional.grid_sample``), concatenated. A small MLP
on ``[xyz, features]`` then fits a body in hundreds of steps instead of the thousands a coordinate
MLP needs, because each feature only has to explain its own neighbourhood. Levels grow geometrically
from ``base_resolution`` to ``max_resolution``; points outside the cube read the border values.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["GridEncoding", "level_resolutions"]

INIT_SCALE = 1e-4
"""Features start uniform in ±this: small enough to leave the MLP's geometric initialisation a sphere,
non-zero so that the first layer's weights on them get gradients."""


def level_resolutions(levels: int, base: int, finest: int) -> list[int]:
    """Grid points per axis of each level: geometric from ``base`` to ``finest`` (both included)."""
    if levels == 1:
        return [int(finest)]
    growth = (finest / base) ** (1.0 / (levels - 1))
    return [int(round(base * growth**k)) for k in range(levels)]


class GridEncoding(nn.Module):
    """Trilinearly interpolated features of ``levels`` dense grids over a cube.

    Args:
        levels: number of grids.
        features: features per grid point and level.
        base_resolution, max_resolution: grid points per axis of the coarsest and finest level.
        side: cube side, metres; the cube is centred on the origin of the points it encodes.
        generator: seeds the feature initialisation.
    """

    def __init__(self, levels: int, features: int, base_resolution: int, max_resolution: int,
                 side: float, generator: torch.Generator | None = None) -> None:
        super().__init__()
        if levels < 1 or features < 1 or not 2 <= base_resolution <= max_resolution:
            raise ValueError(f"GridEncoding: levels {levels}, features {features}, resolutions "
                             f"{base_resolution}..{max_resolution}; expected ≥ 1, ≥ 1 and 2 ≤ base ≤ max")
        if not (math.isfinite(side) and side > 0):
            raise ValueError(f"GridEncoding: side {side}; expected a positive length")
        self.resolutions = level_resolutions(levels, base_resolution, max_resolution)
        self.half = float(side) / 2
        self.grids = nn.ParameterList(
            nn.Parameter((torch.rand(1, features, r, r, r, generator=generator) * 2 - 1) * INIT_SCALE)
            for r in self.resolutions)
        self.out_dim = levels * features

    def forward(self, x: Tensor) -> Tensor:
        """(..., 3) points relative to the cube's centre, metres → (..., levels × features) features."""
        shape = x.shape[:-1]
        u = (x.float() / self.half).reshape(1, 1, 1, -1, 3)  # grid_sample: (x, y, z) → (W, H, D)
        feats = [F.grid_sample(g, u, mode="bilinear", padding_mode="border", align_corners=True)
                 for g in self.grids]  # each (1, F, 1, 1, N)
        return torch.cat(feats, dim=1).reshape(self.out_dim, -1).t().reshape(*shape, self.out_dim)
