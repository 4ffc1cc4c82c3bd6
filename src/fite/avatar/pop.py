"""The POP baseline (Ma et al., ICCV 2021; method §7.2) on fite's networks, losses and training loop.

POP conditions one pose U-Net on a UV posmap of the posed body (root orientation removed) and gives
each outfit a 2-D geometric feature map, smoothed by three bias-free 5×5 convolutions. Both are
bilinearly resampled at the valid pixels of a finer UV query grid; the shared shape decoder sees those
features with the pixel's (u, v) and (p, q) = 0 (one point per pixel) and predicts a residual and a
normal in the body's local frame at that pixel (× 0.02). Points are the posed body at the query pixels
plus the rotated residual; there is no template and no corrector.

``PopSubjectData`` and ``PopModel`` have the interface of :class:`fite.avatar.model.SubjectData` and
:class:`fite.avatar.model.AvatarModel` that training, animation, fitting and evaluation use
(``inputs``, ``base``, ``name``, ``points``, ``body``; ``forward(posmaps, grid, g, p, M)``), so POP
trains with FITE's own loop, losses, schedules and optimiser.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fite.avatar.config import AvatarConfig
from fite.avatar.decoder import ShapeDecoder
from fite.avatar.model import AvatarOutput
from fite.avatar.unet import PoseUNet, sample_features
from fite.body import SkinnedBody
from fite.errors import ConfigError
from fite.posmap.uv import UVPosmap, uv_layout_for

__all__ = ["PopSubjectData", "PopModel", "GeomConv", "build_pop_subject", "initial_feature_map"]


@dataclass(frozen=True)
class PopSubjectData:
    """One outfit for POP: its body's UV posmaps (no template).

    Attributes:
        name: subject name.
        uv: the body's UV rasters and query pixels.
        points: (N, 3) float32 the rest body at the query pixels (pictures, reports).
        body: the subject's body.
    """

    name: str
    uv: UVPosmap
    points: Tensor
    body: SkinnedBody
    novelty: None = None

    def to(self, device: torch.device | str) -> PopSubjectData:
        """The UV rasters, points and body on ``device`` (``self`` when they are there already)."""
        if self.points.device == torch.device(device):
            return self
        return dataclasses.replace(self, uv=self.uv.to(device), points=self.points.to(device),
                                   body=self.body.to(device))

    @property
    def grid(self) -> Tensor:
        """(1, N, 2) grid_sample coordinates of the query pixels (one "view")."""
        return self.uv.query_grid[None]

    def inputs(self, pose: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(B, J, 3) poses → input posmaps (B, 1, 3, h, w), query grid (B, 1, N, 2), the posed body at
        the query pixels (B, N, 3) and their local frames as (B, N, 4, 4) with zero translation."""
        B = pose.shape[0]
        posmaps = self.uv.input_posmaps(pose)
        x = self.uv.query_points(self.uv.posed_vertices(pose))
        M = torch.zeros(B, self.uv.num_points, 4, 4, device=x.device)
        M[..., :3, :3] = self.uv.query_frames(pose)
        M[..., 3, 3] = 1.0
        return posmaps, self.grid[None].expand(B, -1, -1, -1), x, M

    def base(self, pose: Tensor) -> tuple[Tensor, Tensor]:
        """POP's base: the LBS-posed body at the query pixels and its normals (B, N, 3) each."""
        v = self.uv.posed_vertices(pose)
        return self.uv.query_points(v), self.uv.query_normals(v)


def build_pop_subject(name: str, body: SkinnedBody, cfg: AvatarConfig) -> PopSubjectData:
    """Rasterise the body's UV layout (``cfg.uv_template`` or the body's own) at ``cfg.uv_size`` and
    ``cfg.uv_query_size``."""
    uvp = UVPosmap.build(body, uv_layout_for(body, cfg.uv_template or None), input_size=cfg.uv_size,
                         query_size=cfg.uv_query_size)
    rest = uvp.query_points(body.vertices.float()[None])[0]
    return PopSubjectData(name, uvp, rest, body)


class GeomConv(nn.Module):
    """POP's smoothing of the geometric feature map: three 5×5 convolutions, no bias, no activation."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.convs = nn.Sequential(*(nn.Conv2d(channels, channels, 5, padding=2, bias=False) for _ in range(3)))

    def forward(self, g: Tensor) -> Tensor:
        """(B, C, H, W) → (B, C, H, W)."""
        return self.convs(g)


class PopModel(nn.Module):
    """POP's networks: one pose U-Net, the feature-map smoothing and the shared shape decoder.

    Args:
        cfg: the avatar config (``method="pop"``; ``uv_size``, ``c_pose``, ``c_geom``, ``nf``, ``hidden``,
            ``residual_scaling``).
    """

    def __init__(self, cfg: AvatarConfig) -> None:
        super().__init__()
        cfg.validate()
        if cfg.method != "pop":
            raise ConfigError(f"PopModel: config method is {cfg.method!r}; expected 'pop'")
        self.cfg = cfg
        self.unet = PoseUNet(cfg.uv_size, cfg.c_pose, nf=cfg.nf, up_mode=cfg.up_mode, wiring=cfg.unet_wiring,
                             use_dropout=cfg.use_dropout)
        self.geom_conv = GeomConv(cfg.c_geom)
        self.decoder = ShapeDecoder(cfg.c_pose + cfg.c_geom + 4, cfg.hidden)

    def forward(self, posmaps: Tensor, grid: Tensor, g: Tensor, p: Tensor, M: Tensor, *,
                reference: None = None) -> AvatarOutput:
        """POP's forward.

        Args:
            posmaps: (B, 1, 3, h, w) input UV posmaps (root orientation removed).
            grid: (B, 1, N, 2) grid_sample coordinates of the query pixels.
            g: (B, C_geom, h, w) raw geometric feature maps of each item's outfit.
            p: (B, N, 3) the posed body at the query pixels (root orientation included).
            M: (B, N, 4, 4) local frames at the query pixels (rotation block used).
            reference: unused (POP has no novelty gate).
        """
        B, N = p.shape[:2]
        maps = torch.cat([self.unet(posmaps[:, 0]), self.geom_conv(g)], dim=1)  # (B, C, h, w)
        feats = sample_features(maps[:, None], grid)  # (B, C, N)
        uv = 0.5 * (grid[:, 0] + 1.0)  # (B, N, 2) in (0, 1)
        rows = torch.cat([feats.transpose(1, 2), uv, torch.zeros_like(uv)], dim=2).reshape(B * N, -1)
        r, n = self.decoder(rows)
        R = M[..., :3, :3]
        residual = self.cfg.residual_scaling * (R @ r.view(B, N, 3, 1))[..., 0]
        n_hat = F.normalize((R @ n.view(B, N, 3, 1))[..., 0], dim=-1)
        return AvatarOutput(p + residual, n_hat, p, residual, torch.zeros_like(p))


def initial_feature_map(features: Tensor, mode: str) -> Tensor:
    """A new outfit's (C, H, W) feature map from the trained (S, C, H, W): POP's ``mean``, or ``zeros``."""
    if mode == "mean":
        return features.detach().mean(0).float()
    if mode == "zeros":
        return torch.zeros_like(features[0]).float()
    raise ConfigError(f"fit_init {mode!r}: POP takes 'mean' or 'zeros'")
