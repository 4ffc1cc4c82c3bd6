"""The minimal body as a fixed prior of the canonical occupancy (an option, ``TemplateConfig.body_prior``).

The published network learns the whole clothed shape from a sphere. Most of a clothed template is
the minimal body (head, hands, arms, the legs below a skirt), which is known exactly in the canonical
pose. With a prior the logit is ``network(x) + k · clamp(sdf_body(x), −δ, δ)`` (sdf positive inside,
``k = body_prior`` logits per metre, ``δ = body_prior_band``) and the network starts at zero output:
the initial template is the body, with its face and fingers, and the network only has to learn where
the clothing leaves it. The clamp keeps the prior's pull bounded (±k·δ logits), so a garment far
from the body (a skirt's hem) costs the network a bounded logit, not one that grows with the
distance. A fixed field of the canonical body: it is rebuilt from the body and the skinning field's
cube whenever the network is, so checkpoints do not carry it.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from fite.geometry.mesh import edge_counts

__all__ = ["body_distance_grid", "BodyPrior"]


def _is_closed(f: np.ndarray) -> bool:
    """Whether every edge of the faces is shared by exactly two of them (a closed mesh)."""
    return bool((edge_counts(f)[1] == 2).all())


def _signed_distance(q: np.ndarray, v: np.ndarray, f: np.ndarray, closed: bool) -> np.ndarray:
    """Exact signed distances of (N, 3) points to a mesh, positive inside. The sign is the angle-weighted
    pseudonormal's on a closed mesh, else the generalised winding number's (robust to small holes, 2.4×
    slower)."""
    import igl

    kind = igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL if closed else igl.SIGNED_DISTANCE_TYPE_WINDING_NUMBER
    s, *_ = igl.signed_distance(q, v, f, sign_type=kind)
    return -np.asarray(s, dtype=np.float64)


def body_distance_grid(v: np.ndarray, f: np.ndarray, lower: np.ndarray, side: float, resolution: int,
                       band: float) -> np.ndarray:
    """(R+1)³ signed distances of the grid points ``lower + i·side/R`` to a mesh, clamped to ±band.

    Exact (libigl) where the distance is within ``band``; elsewhere only the sign matters after the
    clamp, and it is read from a 4× coarser exact grid. That is exact too: a distance is 1-Lipschitz,
    so the coarse grid's trilinear interpolation errs by at most one coarse cell diagonal, and every
    point farther than ``band`` plus that diagonal from the surface keeps its sign.

    Args:
        v: (V, 3) vertices, metres; f: (F, 3) outward-oriented faces (closed, or with small holes).
        lower: (3,) cube corner; side: cube side, metres; resolution: R cells per axis (divisible by 4).
        band: clamp, metres.

    Returns:
        (R+1, R+1, R+1) float32 array indexed [i_x, i_y, i_z], positive inside.
    """
    if resolution % 4 or resolution < 8:
        raise ValueError(f"resolution {resolution}: expected a multiple of 4, at least 8")
    lower = np.asarray(lower, dtype=np.float64)
    v, f = np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)

    def points(r: int, idx: np.ndarray) -> np.ndarray:
        return lower + idx * (side / r)

    rc = resolution // 4
    ax = np.arange(rc + 1)
    idx_c = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    closed = _is_closed(f)
    coarse = _signed_distance(points(rc, idx_c), v, f, closed).reshape((rc + 1,) * 3)
    fine = F.interpolate(torch.from_numpy(coarse)[None, None], size=(resolution + 1,) * 3, mode="trilinear",
                         align_corners=True)[0, 0].numpy()
    near = np.abs(fine) < band + math.sqrt(3) * side / rc
    idx_f = np.argwhere(near)
    fine[near] = _signed_distance(points(resolution, idx_f), v, f, closed)
    return np.clip(fine, -band, band).astype(np.float32)


class BodyPrior(nn.Module):
    """``scale · clamp(sdf_body, −band, band)`` at canonical points, by trilinear interpolation.

    Args:
        grid: (R+1)³ clamped signed distances over the cube (:func:`body_distance_grid`).
        side: cube side, metres (the points it reads are centred on the cube's centre).
        scale: logits per metre.
    """

    def __init__(self, grid: np.ndarray | Tensor, side: float, scale: float) -> None:
        super().__init__()
        g = torch.as_tensor(np.asarray(grid), dtype=torch.float32)
        if g.ndim != 3 or len(set(g.shape)) != 1:
            raise ValueError(f"grid of shape {tuple(g.shape)}: expected a cube (R+1, R+1, R+1)")
        # grid_sample reads (N, C, D, H, W) at (x → W, y → H, z → D): the [i_x, i_y, i_z] array reversed
        self.register_buffer("volume", g.permute(2, 1, 0)[None, None].contiguous(), persistent=False)
        self.half_side = float(side) / 2
        self.scale = float(scale)

    def forward(self, x: Tensor) -> Tensor:
        """(..., 3) points centred on the cube's centre (as the network sees them) → (...) logits."""
        u = (x.float() / self.half_side).reshape(1, 1, 1, -1, 3)
        d = F.grid_sample(self.volume, u, mode="bilinear", padding_mode="border", align_corners=True)
        return self.scale * d.reshape(x.shape[:-1])

    @classmethod
    def of_body(cls, v: np.ndarray, f: np.ndarray, centre: Tensor, side: float, *, scale: float, band: float,
                resolution: int) -> BodyPrior:
        """The prior of a canonical body mesh over the cube of ``centre`` and ``side``."""
        lower = centre.detach().double().numpy() - side / 2
        return cls(body_distance_grid(v, f, lower, side, resolution, band), side, scale)
