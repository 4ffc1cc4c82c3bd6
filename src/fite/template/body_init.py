"""Start the canonical occupancy network from the minimal body instead of a sphere (an option).

The published network starts as an occupied sphere (geometric initialisation) and learns the whole
clothed shape from the aggregated correspondence loss. Most of a clothed template is the minimal body
itself (head, hands, arms, the legs below a skirt), which is known exactly in the canonical pose. With
``TemplateConfig.init="body"`` the network is first fitted for ``init_steps`` steps to the canonical
body's occupancy by direct BCE on labelled points (near the body's surface and uniform over the
field's cube, labelled by the winding number), so that the correspondence training only has to learn
where the clothing departs from the body. The fit draws every pose condition of the training frames,
so the start is the same field for every pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F

from fite.body import SkinnedBody
from fite.geometry.occupancy import OccupancyQuery
from fite.geometry.sampling import sample_surface
from fite.template.config import TemplateConfig

__all__ = ["BodySamples", "body_samples", "fit_body"]


@dataclass(frozen=True)
class BodySamples:
    """Labelled canonical points of the minimal body.

    Attributes:
        x_c: (P, 3) float32 canonical points; label: (P,) float32, 1 inside the body.
    """

    x_c: Tensor
    label: Tensor


def body_samples(body: SkinnedBody, canonical_pose: Tensor, lower: np.ndarray, side: float,
                 cfg: TemplateConfig, *, seed: int) -> BodySamples:
    """``init_pool`` points: 8 of 9 near the canonical body's surface (Gaussian offsets of
    ``local_sigma``, half of them at a tenth of it), 1 of 9 uniform in the cube [lower, lower + side]³."""
    v = body.posed_vertices(canonical_pose.to(torch.float64)).detach().cpu().numpy()
    f = body.faces.cpu().numpy()
    rng = np.random.default_rng(seed)
    n_uniform = cfg.init_pool // 9
    n_near = cfg.init_pool - n_uniform
    surf = sample_surface(v, f, n_near, rng=rng).points
    sigma = np.where(np.arange(n_near) % 2 == 0, cfg.local_sigma, 0.1 * cfg.local_sigma)[:, None]
    near = surf + sigma * rng.standard_normal((n_near, 3))
    uniform = np.asarray(lower, dtype=np.float64) + side * rng.random((n_uniform, 3))
    x = np.concatenate([near, uniform])
    label = OccupancyQuery(v, f, accuracy=cfg.occupancy_accuracy).inside(x)
    return BodySamples(torch.from_numpy(x).float(), torch.from_numpy(label).float())


def fit_body(model: torch.nn.Module, samples: BodySamples, cond: Tensor, cfg: TemplateConfig, *,
             generator: torch.Generator) -> float:
    """Fit ``model`` (an OccupancyNetwork) to the body's labels for ``init_steps`` Adam steps at ``lr``
    (its own optimiser, discarded after), ``init_points`` points a step, each with the condition of a
    random training frame from ``cond`` (F, D). Returns the last step's BCE."""
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    loss = torch.zeros(())
    P = len(samples.x_c)
    dev = cond.device  # the model's: the samples go there once, the draws stay on the CPU generator
    x_c, label = samples.x_c.to(dev), samples.label.to(dev)
    for _ in range(cfg.init_steps):
        pick = torch.randint(P, (cfg.init_points,), generator=generator).to(dev)
        frame = torch.randint(len(cond), (cfg.init_points,), generator=generator).to(dev)
        logit = model.flat(x_c[pick], cond, frame)
        loss = F.binary_cross_entropy_with_logits(logit, label[pick])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
    return float(loss.detach())
