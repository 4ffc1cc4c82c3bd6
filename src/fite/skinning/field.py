"""SkinningField: diffused skinning weights on the canonical cube, queried as in method §2.6.

The query is ``grid_sample(grid, u, mode="bilinear", align_corners=False, padding_mode="border")``
with u = 2(x − c)/E, c the centre of the canonical body's bounding box and E = 1.1 × its largest
extent: cell centres are read exactly and points outside the cube take the face values. Gradients
are available through autograd or, for all channels at once, from ``gradient`` (analytic trilinear).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from fite._util.checks import check_finite, check_shape
from fite._util.tensors import dataclass_to
from fite.skinning.grid import CUBE_SCALE


@dataclass(frozen=True)
class SkinningField:
    """Diffused skinning weights on a regular grid, canonical frame, metres.

    Attributes:
        grid: (J, R, R, R) float32 weights in z-y-x order as grid_sample reads them; rows sum to 1.
        bbox: (2, 3) float64 min and max corners of the canonical body; the cube derives from it.
        canonical_pose: (J, 3) float64 axis-angle canonical pose the field was solved in.
        body_hash: hash of the SkinnedBody (``SkinnedBody.hash``).
        leg_angle_deg: the canonical leg angle, degrees.
        joint_names: J joint names.
    """

    grid: Tensor
    bbox: Tensor
    canonical_pose: Tensor
    body_hash: str
    leg_angle_deg: float
    joint_names: tuple[str, ...]

    # ----------------------------------------------------------------- geometry
    @property
    def resolution(self) -> int:
        return int(self.grid.shape[-1])

    @property
    def num_joints(self) -> int:
        return int(self.grid.shape[0])

    @property
    def centre(self) -> Tensor:
        """(3,) cube centre (bbox centre)."""
        return (self.bbox[0] + self.bbox[1]) / 2

    @property
    def side(self) -> float:
        """Cube side E = 1.1 × max bbox extent, metres."""
        return float(CUBE_SCALE * (self.bbox[1] - self.bbox[0]).max())

    def to(self, device=None, dtype=None) -> SkinningField:
        """Move the tensors (``dtype`` applies to the grid only; geometry stays float64)."""
        moved = dataclass_to(self, device, None)
        if dtype is not None and moved.grid.dtype != dtype:
            moved = dataclasses.replace(moved, grid=moved.grid.to(dtype))
        return moved

    def validate(self) -> SkinningField:
        dims = check_shape("grid", self.grid, "J R R R", kind="float")
        check_shape("bbox", self.bbox, "2 3", kind="float")
        check_shape("canonical_pose", self.canonical_pose, "J 3", dims=dims, kind="float")
        check_finite("grid", self.grid)
        if len(self.joint_names) != dims["J"]:
            raise ValueError(f"{len(self.joint_names)} joint names for {dims['J']} channels")
        return self

    # ----------------------------------------------------------------- queries
    def normalise(self, x_c: Tensor) -> Tensor:
        """(..., 3) metres → (..., 3) grid_sample coordinates u = 2(x − c)/E (method §2.6)."""
        c = self.centre.to(device=x_c.device, dtype=x_c.dtype)
        return 2.0 * (x_c - c) / self.side

    def query(self, x_c: Tensor) -> Tensor:
        """Trilinear weights at canonical points, border-clamped outside the cube.

        Args:
            x_c: (..., 3) float canonical points, metres.

        Returns:
            w: (..., J) weights with x_c's dtype and device (autograd flows to x_c and the grid).
        """
        check_shape("x_c", x_c, "* 3", kind="float")
        lead = x_c.shape[:-1]
        u = self.normalise(x_c.reshape(1, 1, 1, -1, 3)).to(self.grid.dtype)
        w = torch.nn.functional.grid_sample(
            self.grid[None], u, mode="bilinear", padding_mode="border", align_corners=False
        )  # (1, J, 1, 1, N)
        return w[0, :, 0, 0].T.reshape(*lead, self.num_joints).to(x_c.dtype)

    def gradient(self, x_c: Tensor) -> tuple[Tensor, Tensor]:
        """Weights and their spatial gradients (analytic trilinear, zero across a clamped face).

        Args:
            x_c: (N, 3) float canonical points, metres.

        Returns:
            w: (N, J) weights; dw: (N, J, 3) ∂w/∂x, per metre, x-y-z.
        """
        check_shape("x_c", x_c, "N 3", kind="float")
        R = self.resolution
        s = (self.normalise(x_c) + 1.0) * (R / 2.0) - 0.5  # (N, 3) index coordinates
        inside = (s >= 0) & (s <= R - 1)
        s = s.clamp(0, R - 1)
        i0 = s.floor().long().clamp(max=R - 2)
        t = (s - i0).to(self.grid.dtype)
        g = self.grid.reshape(self.num_joints, -1)
        w = torch.zeros(len(x_c), self.num_joints, dtype=self.grid.dtype, device=x_c.device)
        dw = torch.zeros(len(x_c), self.num_joints, 3, dtype=self.grid.dtype, device=x_c.device)
        for corner in range(8):
            o = torch.tensor([(corner >> a) & 1 for a in range(3)], device=x_c.device)
            idx = i0 + o
            val = g[:, (idx[:, 2] * R + idx[:, 1]) * R + idx[:, 0]].T  # (N, J)
            f = torch.where(o == 1, t, 1 - t)  # (N, 3)
            df = (2 * o - 1).to(t.dtype)
            w += val * f.prod(1, keepdim=True)
            for a in range(3):
                others = [b for b in range(3) if b != a]
                dw[:, :, a] += val * (df[a] * f[:, others[0]] * f[:, others[1]])[:, None]
        dw = dw * inside.to(dw.dtype)[:, None, :] * (R / self.side)
        return w.to(x_c.dtype), dw.to(x_c.dtype)


def field_metadata(field: SkinningField) -> dict[str, np.ndarray]:
    """The provenance arrays a saved field carries (method §2), so a load can check what it was made from."""
    return {
        "body_hash": np.array(field.body_hash, dtype=np.str_),
        "leg_angle_deg": np.float64(field.leg_angle_deg),
        "canonical_pose": field.canonical_pose.detach().cpu().numpy().astype(np.float64),
        "bbox": field.bbox.detach().cpu().numpy().astype(np.float64),
        "resolution": np.int64(field.resolution),
        "joint_names": np.array(field.joint_names, dtype=np.str_),
    }
