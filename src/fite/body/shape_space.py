"""Bodies whose rest shape depends on a few parameters, differentiably: what body fitting optimises.

A shape space gives, for an unconstrained parameter vector u, the rest vertices and joints of the body
(torch, with gradients), the prior on u, a readable description of the shape and the exact
:class:`SkinnedBody` for it. Skinning weights, faces and the skeleton's tree do not depend on the
shape. Two kinds:

- :class:`LinearShapeSpace`: v = v₀ + Σ_s u_s D_s, joints = j₀ + Σ_s u_s E_s. SMPL's betas
  (:meth:`LinearShapeSpace.from_smpl`: D = shapedirs, E = J_regressor · D), or a fixed body with no
  shape dims at all (:meth:`LinearShapeSpace.fixed`: only poses are fitted).
- :class:`AnnyShapeSpace`: anny's own phenotype model (blend shapes of the phenotype values, joints
  from its rig), kept in memory and evaluated with gradients; each fitted phenotype value is
  lo + (hi − lo)·σ(u), so it never leaves anny's range.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from fite.body.skinned_body import SkinnedBody
from fite.errors import BodyModelError

__all__ = ["ShapeSpace", "LinearShapeSpace", "AnnyShapeSpace", "ANNY_FITTED", "body_height"]

ANNY_FITTED = ("gender", "height", "weight", "muscle", "proportions")
"""The phenotype values fitted by default; the others keep their given (or default) values."""


class ShapeSpace:
    """Interface: ``template`` (faces, weights, parents, names of every body of the space), ``dim``,
    ``initial()``, ``rest(u)``, ``prior(u)``, ``describe(u)`` and ``body(u)``."""

    template: SkinnedBody
    dim: int

    def initial(self) -> Tensor:
        """(S,) float64 start parameters."""
        raise NotImplementedError

    def rest(self, u: Tensor) -> tuple[Tensor, Tensor]:
        """(V, 3) rest vertices and (J, 3) rest joints for (S,) parameters, differentiable in u."""
        raise NotImplementedError

    def prior(self, u: Tensor) -> Tensor:
        """Scalar penalty of an unlikely shape (0 at the start)."""
        raise NotImplementedError

    def describe(self, u: Tensor) -> dict:
        """The shape as plain numbers (phenotype values or betas), for subject.json."""
        raise NotImplementedError

    def body(self, u: Tensor) -> SkinnedBody:
        """The exact body of the shape, float64, ready to be written as ``body.npz``."""
        raise NotImplementedError


@dataclass
class LinearShapeSpace(ShapeSpace):
    """v = v₀ + Σ u_s D_s, joints = j₀ + Σ u_s E_s over a template body; prior Σ u_s² · ``prior_weight``.

    Attributes:
        template: the body at u = 0 (its faces, weights, tree, names and T-pose are every shape's).
        vertex_dirs: (S, V, 3) float64 vertex directions D.
        joint_dirs: (S, J, 3) float64 joint directions E.
        label: "betas" for SMPL, a free name otherwise (subject.json's key).
    """

    template: SkinnedBody
    vertex_dirs: Tensor
    joint_dirs: Tensor
    label: str = "betas"

    def __post_init__(self) -> None:
        V, J = self.template.num_vertices, self.template.num_joints
        S = int(self.vertex_dirs.shape[0])
        if tuple(self.vertex_dirs.shape) != (S, V, 3) or tuple(self.joint_dirs.shape) != (S, J, 3):
            raise BodyModelError(f"shape space: directions {tuple(self.vertex_dirs.shape)} and "
                                 f"{tuple(self.joint_dirs.shape)}; expected ({S}, {V}, 3) and ({S}, {J}, 3)")
        self.dim = S

    @classmethod
    def fixed(cls, body: SkinnedBody) -> LinearShapeSpace:
        """A body whose shape is known: no shape parameters."""
        V, J = body.num_vertices, body.num_joints
        return cls(body, torch.zeros(0, V, 3, dtype=torch.float64), torch.zeros(0, J, 3, dtype=torch.float64),
                   label="none")

    @classmethod
    def from_smpl(cls, model, num_betas: int = 10) -> LinearShapeSpace:
        """SMPL-family betas: the mean body of ``model`` (a :class:`fite.body.smpl.SmplModel`) and its
        first ``num_betas`` shape blend shapes."""
        from fite.body.smpl import body_from_smpl

        S = min(int(num_betas), model.num_betas)
        dirs = torch.tensor(np.ascontiguousarray(np.moveaxis(model.shapedirs[:, :, :S], 2, 0)), dtype=torch.float64)
        jdirs = torch.einsum("jv,svc->sjc", torch.tensor(model.J_regressor, dtype=torch.float64), dirs)
        return cls(body_from_smpl(model), dirs, jdirs, label="betas")

    def initial(self) -> Tensor:
        return torch.zeros(self.dim, dtype=torch.float64)

    def rest(self, u: Tensor) -> tuple[Tensor, Tensor]:
        t = self.template
        v = t.vertices.to(u.dtype) + torch.einsum("s,svc->vc", u, self.vertex_dirs.to(u.dtype))
        j = t.joints.to(u.dtype) + torch.einsum("s,sjc->jc", u, self.joint_dirs.to(u.dtype))
        return v, j

    def prior(self, u: Tensor) -> Tensor:
        return (u ** 2).sum()

    def describe(self, u: Tensor) -> dict:
        return {self.label: [round(float(x), 6) for x in u]} if self.dim else {}

    def body(self, u: Tensor) -> SkinnedBody:
        if self.dim == 0:
            return self.template
        with torch.no_grad():
            v, j = self.rest(u.detach().to(torch.float64))
        src = self.template.source_info | {self.label: [float(x) for x in u]}
        return replace(self.template, vertices=v.contiguous(), joints=j.contiguous(),
                       source=json.dumps(src, sort_keys=True), _hash=[]).validate(where="fitted body")


class AnnyShapeSpace(ShapeSpace):
    """anny's phenotype model in fite's frame and SMPL's joint order, evaluated with gradients.

    Args:
        phenotype: the values of the phenotypes that are not fitted, and the start of those fitted
            (missing names: anny's defaults, as :func:`fite.body.anny_rig.check_phenotype`).
        fitted: the phenotype names fitted; the prior is Σ (value − start)² over them, in anny's units.
    """

    def __init__(self, phenotype: dict[str, float] | None = None, fitted: Sequence[str] = ANNY_FITTED) -> None:
        from fite.body.anny_rig import (
            AXIS_CHANGE,
            PHENOTYPE_NAMES,
            body_from_model,
            check_phenotype,
            make_anny_model,
            smpl_permutation,
        )
        from fite.body.phenotypes import PHENOTYPE_RANGES

        unknown = [n for n in fitted if n not in PHENOTYPE_NAMES]
        if unknown:
            raise BodyModelError(f"anny shape space: unknown phenotype(s) {', '.join(unknown)}; expected some of "
                                 f"{', '.join(PHENOTYPE_NAMES)}")
        self.start = check_phenotype(dict(phenotype or {}))
        self.fitted = tuple(fitted)
        self.model = make_anny_model("body")
        self._perm = smpl_permutation(list(self.model.bone_labels), list(self.model.bone_parents))
        self._C = torch.from_numpy(AXIS_CHANGE)
        self._ranges = torch.tensor([PHENOTYPE_RANGES[n] for n in self.fitted], dtype=torch.float64).reshape(-1, 2)
        self._body_from_model = body_from_model
        self.template, _ = body_from_model(self.model, self.start, "body")
        self.dim = len(self.fitted)

    def _values(self, u: Tensor) -> Tensor:
        lo, hi = self._ranges[:, 0].to(u.dtype), self._ranges[:, 1].to(u.dtype)
        return lo + (hi - lo) * torch.sigmoid(u)

    def initial(self) -> Tensor:
        lo, hi = self._ranges[:, 0], self._ranges[:, 1]
        x = torch.tensor([self.start[n] for n in self.fitted], dtype=torch.float64)
        t = ((x - lo) / (hi - lo)).clamp(1e-3, 1 - 1e-3)
        return torch.log(t / (1 - t))

    def phenotype(self, u: Tensor) -> dict[str, Tensor | float]:
        """Every phenotype value: the fitted ones as tensors of ``u``, the others as given."""
        vals = self._values(u)
        return {n: (vals[self.fitted.index(n)] if n in self.fitted else v) for n, v in self.start.items()}

    def rest(self, u: Tensor) -> tuple[Tensor, Tensor]:
        kw = {n: (v.reshape(1).to(torch.float64) if isinstance(v, Tensor) else
                  torch.tensor([v], dtype=torch.float64)) for n, v in self.phenotype(u).items()}
        out = self.model(phenotype_kwargs=kw)
        C = self._C.to(u.dtype)
        v = out["rest_vertices"][0].to(u.dtype) @ C.T
        j = out["rest_bone_heads"][0].to(u.dtype)[self._perm] @ C.T
        return v, j

    def prior(self, u: Tensor) -> Tensor:
        start = torch.tensor([self.start[n] for n in self.fitted], dtype=u.dtype)
        return ((self._values(u) - start) ** 2).sum()

    def describe(self, u: Tensor) -> dict:
        return {"phenotype": {n: round(float(v), 6) for n, v in self.phenotype(u.detach()).items()}}

    def body(self, u: Tensor) -> SkinnedBody:
        from fite.body.phenotypes import PHENOTYPE_RANGES

        values = {n: float(v) for n, v in self.phenotype(u.detach()).items()}
        values = {n: min(max(v, PHENOTYPE_RANGES[n][0]), PHENOTYPE_RANGES[n][1]) for n, v in values.items()}
        return self._body_from_model(self.model, values, "body")[0]


def body_height(vertices: Tensor, up: int = 1) -> Tensor:
    """The rest body's extent along the up axis (metres); its gradient reaches the top and bottom vertex."""
    y = vertices[:, up]
    return y.amax() - y.amin()
