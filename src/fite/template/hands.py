"""Hand handling of stage 1 (method §3.6), with the intended boxes, for any body with hand joints.

The palm centres are defined by the hand joints in the canonical pose: wrist + ``palm_fraction`` ×
(hand − wrist) (SMPL's palm vertices 2005/5509 sit about there). Candidates whose canonical position
lies in a finger box are invalid: for the left hand (+x), x_p < x < x_p + 0.2, |y − y_p| < 0.08 and
|z − z_p| < 0.1 (mirrored for the right hand). Deviation (method §6.2): the published test compares y
with z_p − 0.1 and reuses the left hand's y and z for the right box; here each box uses its own palm.
Near-hand supervision labels points near the minimal body's hands against the canonical minimal mesh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from fite.body import SkinnedBody
from fite.geometry.mesh import vertex_normals
from fite.geometry.occupancy import OccupancyQuery
from fite.template.config import TemplateConfig

HAND_JOINTS = {"left": ("left_wrist", "left_hand"), "right": ("right_wrist", "right_hand")}


@dataclass(frozen=True)
class HandRegions:
    """Palm centres and the finger boxes around them (canonical frame, metres).

    Attributes:
        palms: (2, 3) float32 left and right palm centres.
        box: (3,) float32 box extents (x length from the palm outwards, y and z half sizes).
        wrists: (2, 3) float32 wrist joints (None: not known).
    """

    palms: Tensor
    box: Tensor
    wrists: Tensor | None = None

    def contains(self, x_c: Tensor) -> Tensor:
        """(..., 3) canonical points → (...) bool, True inside either finger box."""
        out = torch.zeros(x_c.shape[:-1], dtype=torch.bool, device=x_c.device)
        for side, sign in ((0, 1.0), (1, -1.0)):
            p = self.palms[side].to(x_c)
            d = x_c - p
            along = sign * d[..., 0]
            inside = (along > 0) & (along < self.box[0])
            inside &= (d[..., 1].abs() < self.box[1]) & (d[..., 2].abs() < self.box[2])
            out |= inside
        return out

    def boxes(self, *, from_wrist: bool = False,
              margin: float = 0.0) -> list[tuple[np.ndarray, np.ndarray]]:
        """The two finger boxes as axis-aligned (lo, hi) corners, float64 (left, then right);
        ``from_wrist`` starts them ``margin`` metres inside the wrist joint instead of at the palm."""
        out = []
        half = np.array([0.0, float(self.box[1]), float(self.box[2])])
        for side, sign in ((0, 1.0), (1, -1.0)):
            p = self.palms[side].double().numpy().copy()
            far = p + np.array([sign * float(self.box[0]), 0.0, 0.0])
            if from_wrist and self.wrists is not None:
                p[0] = float(self.wrists[side, 0]) - sign * margin
            out.append((np.minimum(p, far) - half, np.maximum(p, far) + half))
        return out


def hand_regions(body: SkinnedBody, canonical_pose: Tensor, cfg: TemplateConfig) -> HandRegions | None:
    """Palm centres from the hand joints (None when the body has no wrist/hand joints)."""
    names = body.joint_names
    if not all(n in names for pair in HAND_JOINTS.values() for n in pair):
        return None
    joints = body.kinematics(canonical_pose).joints[0]  # (J, 3) canonical joints
    palms, wrists = [], []
    for wrist, hand in HAND_JOINTS.values():
        a, b = joints[names.index(wrist)], joints[names.index(hand)]
        palms.append(a + cfg.palm_fraction * (b - a))
        wrists.append(a)
    return HandRegions(palms=torch.stack(palms).float(), box=torch.tensor(cfg.hand_box).float(),
                       wrists=torch.stack(wrists).float())


@dataclass(frozen=True)
class HandSamples:
    """Labelled points near the canonical minimal body's hands.

    Attributes:
        x_c: (H, 3) float32 canonical points.
        label: (H,) float32 1 inside the minimal body, 0 outside.
    """

    x_c: Tensor
    label: Tensor


def hand_samples(
    body: SkinnedBody,
    canonical_pose: Tensor,
    regions: HandRegions,
    cfg: TemplateConfig,
    *,
    generator: torch.Generator,
) -> HandSamples:
    """Near-hand supervision points (method §3.6), drawn once; each step takes a random subset.

    Vertices beyond the palm centre minus ``hand_margin`` are offset along their normal by
    ``hand_sigma`` × N(0, 1). Deviation (method §6.2): the published offset multiplies a 3-vector of
    noise by the normal elementwise; here the offset is along the normal as intended. Deviation: the
    points are drawn once (``hand_pool`` of them) instead of every step. With ``hand_box_fraction``
    (deviation), that share of them is uniform in the finger boxes instead: there every scan candidate
    is invalid, so without them nothing but the near-surface points says what lies beyond the fingers.
    """
    v = body.posed_vertices(canonical_pose).detach().cpu().numpy()
    f = body.faces.cpu().numpy()
    n = vertex_normals(v, f, method="trimesh")
    lx = float(regions.palms[0, 0]) - cfg.hand_margin
    rx = float(regions.palms[1, 0]) + cfg.hand_margin
    sel = np.flatnonzero((v[:, 0] > lx) | (v[:, 0] < rx))
    if len(sel) == 0:
        return HandSamples(torch.zeros(0, 3), torch.zeros(0))
    pick = torch.randint(len(sel), (cfg.hand_pool,), generator=generator).numpy()
    eps = torch.randn(cfg.hand_pool, 1, generator=generator, dtype=torch.float64).numpy()
    pts = v[sel[pick]] + cfg.hand_sigma * eps * n[sel[pick]]
    n_box = int(round(cfg.hand_box_fraction * cfg.hand_pool))
    if n_box:  # uniform in the finger boxes, where every scan candidate is invalid
        boxes = regions.boxes()
        which = torch.randint(len(boxes), (n_box,), generator=generator).numpy()
        u = torch.rand(n_box, 3, generator=generator, dtype=torch.float64).numpy()
        lo = np.stack([boxes[k][0] for k in which])
        hi = np.stack([boxes[k][1] for k in which])
        pts = np.concatenate([pts[: cfg.hand_pool - n_box], lo + u * (hi - lo)])
    label = OccupancyQuery(v, f, accuracy=cfg.occupancy_accuracy).inside(pts)
    return HandSamples(torch.from_numpy(pts).float(), torch.from_numpy(label).float())
