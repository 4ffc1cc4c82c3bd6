"""The pose-conditioned occupancy MLP of stage 1 (method §3.4, IDR/IGR style).

``depth`` hidden layers of ``width`` units with Softplus(β) and weight normalisation, a skip at
``skip_layer`` that concatenates the pose embedding and the input point and divides by √2, and one
output logit (positive inside). The pose condition is the non-root joint angles / π (3(J − 1) values,
root excluded whatever J is), embedded linearly to ``cond_embed_dim``. Geometric initialisation makes
the initial field a sphere that is occupied inside. With ``encoding="grid"`` (an option, not the
published network) the first layer also reads the features of a multi-resolution grid over the
canonical cube (:class:`fite.template.grid.GridEncoding`). With a body prior (an option,
:mod:`fite.template.body_prior`) the logit is the network's plus a fixed field of the minimal body.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn.utils.parametrizations import weight_norm

from fite._util.checks import check_shape
from fite.template.config import TemplateConfig
from fite.template.grid import GridEncoding


def pose_condition(pose: Tensor) -> Tensor:
    """(..., J, 3) axis-angle poses → (..., 3(J − 1)) non-root angles / π (method §3.4)."""
    return pose[..., 1:, :].flatten(-2) / math.pi


class OccupancyNetwork(nn.Module):
    """Occupancy logits of canonical points given a pose condition.

    Args:
        num_joints: J of the body (the condition has 3(J − 1) values).
        cfg: network settings (width, depth, skip_layer, cond_embed_dim, softplus_beta, init_radius).
        centre: (3,) canonical point subtracted from the inputs (the field's cube centre), metres.
        side: side of the canonical cube the grid encoding covers, metres (``encoding="grid"``).
    """

    def __init__(self, num_joints: int, cfg: TemplateConfig, centre: Tensor | None = None,
                 side: float = 2.0, prior: nn.Module | None = None) -> None:
        super().__init__()
        if num_joints < 2:
            raise ValueError(f"num_joints must be >= 2, got {num_joints}")
        self.num_joints = int(num_joints)
        self.skip = int(cfg.skip_layer)
        w, d_in, e = int(cfg.width), 3, int(cfg.cond_embed_dim)
        self.cond_dim = 3 * (num_joints - 1)
        self.register_buffer(
            "centre", torch.zeros(3) if centre is None else centre.detach().float().reshape(3)
        )
        self.embed = nn.Linear(self.cond_dim, e)  # method §3.4: no activation, no weight norm
        self.grid = None
        if cfg.encoding == "grid":
            self.grid = GridEncoding(cfg.grid_levels, cfg.grid_features, cfg.grid_base_resolution,
                                     cfg.grid_max_resolution, side)
        if cfg.encoding == "fourier":  # frequencies 2^k π / side: wavelengths 2·side down to 2·side / 2^(L−1)
            self.register_buffer("fourier", (2.0 ** torch.arange(cfg.fourier_octaves)) * math.pi / side)
        else:
            self.fourier = None
        d_first = d_in + (self.grid.out_dim if self.grid is not None else 0) + (
            6 * cfg.fourier_octaves if cfg.encoding == "fourier" else 0)
        dims_in = [d_first] + [w] * cfg.depth
        dims_out = [w] * cfg.depth + [1]
        dims_out[self.skip - 1] = w - d_in  # the skip adds xyz back
        dims_in[self.skip] = w - d_in + e + d_in
        layers = []
        for k, (a, b) in enumerate(zip(dims_in, dims_out, strict=True)):
            lin = nn.Linear(a, b)
            last = k == len(dims_in) - 1
            if last and prior is not None:  # the prior is the initial field: the network starts at ~0
                nn.init.normal_(lin.weight, 0.0, 1e-4)
                nn.init.zeros_(lin.bias)
            elif last:
                nn.init.normal_(lin.weight, mean=-math.sqrt(math.pi) / math.sqrt(a), std=1e-4)
                nn.init.constant_(lin.bias, float(cfg.init_radius))
            else:
                nn.init.normal_(lin.weight, 0.0, math.sqrt(2) / math.sqrt(b))
                nn.init.zeros_(lin.bias)
                if k == 0 and self.fourier is not None:
                    with torch.no_grad():  # the sines start unused, so the initial field is the sphere
                        lin.weight[:, d_in:] = 0.0
                if k == self.skip:
                    # Deviation (method §3.4): the embedding's columns start at zero, so the initial
                    # sphere is the same for every pose.
                    with torch.no_grad():
                        lin.weight[:, w - d_in : w - d_in + e] = 0.0
            layers.append(weight_norm(lin))
        self.layers = nn.ModuleList(layers)
        if cfg.body_prior > 0 and prior is None:
            raise ValueError("cfg.body_prior > 0 needs the prior (fite.template.body_prior.BodyPrior)")
        self.prior = prior
        """Fixed logits added to the network's (``BodyPrior`` of centred points), or None."""
        self.act = nn.Softplus(beta=float(cfg.softplus_beta))
        self.logit_scale = float(cfg.logit_scale)
        self.fourier_progress = 1.0
        """Share of the sine/cosine octaves switched on (training sets it from ``fourier_anneal``)."""
        self.hidden_bf16 = False
        """Hidden 256→256 products in bfloat16 (autocast); see ``TemplateConfig.train_precision``."""

    def octave_weights(self) -> Tensor:
        """(L,) weights of the sine/cosine octaves: all 1 once ``fourier_progress`` reaches 1; before,
        octave k fades in as L·progress passes from k to k + 1 (a cosine ramp), coarse before fine."""
        L = len(self.fourier)
        t = (self.fourier_progress * L - torch.arange(L, dtype=torch.float32)).clamp(0.0, 1.0)
        return 0.5 * (1 - torch.cos(math.pi * t)).to(self.fourier.device)

    def forward(self, x_c: Tensor, cond: Tensor) -> Tensor:
        """Occupancy logits.

        Args:
            x_c: (B, N, 3) float32 canonical points, metres.
            cond: (B, 3(J − 1)) float32 pose conditions (``pose_condition``).

        Returns:
            logit: (B, N) float32, positive inside.
        """
        check_shape("x_c", x_c, "B N 3", kind="float")
        check_shape("cond", cond, f"B {self.cond_dim}", dims={"B": x_c.shape[0]}, kind="float")
        x = x_c - self.centre.to(x_c.dtype)
        z = self.embed(cond)[:, None, :].expand(-1, x.shape[1], -1)  # (B, N, E)
        return self._mlp(x, z)

    def flat(self, x_c: Tensor, cond: Tensor, frame: Tensor) -> Tensor:
        """Logits of points that each name their frame: (C, 3), (F, D), (C,) int64 → (C,).

        One network call over all points, with each point's own pose embedding.
        """
        x = x_c - self.centre.to(x_c.dtype)
        z = self.embed(cond)[frame]  # (C, E)
        return self._mlp(x, z)

    def _mlp(self, x: Tensor, z: Tensor) -> Tensor:
        """The layers on centred points x (..., 3) with their pose embeddings z (..., E) → logits (...)."""
        h, last = x, len(self.layers) - 1
        if self.grid is not None:
            h = torch.cat([x.float(), self.grid(x)], dim=-1)
        elif self.fourier is not None:
            a = x.float()[..., :, None] * self.fourier  # (..., 3, L)
            w = self.octave_weights()
            h = torch.cat([x.float(), (torch.sin(a) * w).flatten(-2), (torch.cos(a) * w).flatten(-2)], dim=-1)
        for k, lin in enumerate(self.layers):
            if k == self.skip:
                h = torch.cat([h.float(), z, x], dim=-1) / math.sqrt(2)
            low = self.hidden_bf16 and k not in (0, self.skip, last)  # xyz enters at full precision
            with torch.autocast(h.device.type, dtype=torch.bfloat16, enabled=low):
                h = lin(h if low else h.float())
            if k < last:
                h = self.act(h)
        out = h[..., 0].float() * self.logit_scale
        return out if self.prior is None else out + self.prior(x)


def make_optimiser(model: OccupancyNetwork, cfg: TemplateConfig) -> torch.optim.Adam:
    """Adam at ``cfg.lr`` (published); a grid's features get their own group at ``cfg.grid_lr`` (its
    ``lr_scale`` keeps that ratio under a schedule), and the fused kernel updates their millions of
    values in one pass."""
    if model.grid is None:
        return torch.optim.Adam(model.parameters(), lr=cfg.lr)
    grid = list(model.grid.parameters())
    ids = {id(p) for p in grid}
    rest = [p for p in model.parameters() if id(p) not in ids]
    device = grid[0].device.type
    fused = device in ("cpu", "cuda")
    return torch.optim.Adam([{"params": rest}, {"params": grid, "lr": cfg.grid_lr,
                                                    "lr_scale": cfg.grid_lr / cfg.lr}], lr=cfg.lr, fused=fused)


def bf16_available(device: torch.device | str = "cpu") -> bool:
    """Whether bfloat16 products are native here (CPU: AMX or AVX512-BF16; CUDA: bf16 support)."""
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    try:  # private but stable probes; an older torch without them means "no"
        return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())
    except AttributeError:
        return False


def resolve_precision(name: str, device: torch.device | str = "cpu") -> str:
    """``auto`` → ``bfloat16`` where :func:`bf16_available`, else ``float32``; others unchanged."""
    if name == "auto":
        return "bfloat16" if bf16_available(device) else "float32"
    return name
