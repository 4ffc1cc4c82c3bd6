"""Which networks and feature shapes a config's ``method`` trains: FITE's or the POP baseline's."""

from __future__ import annotations

from fite.avatar.config import AvatarConfig
from fite.avatar.model import AvatarModel, SubjectData
from fite.avatar.pop import PopModel, PopSubjectData

__all__ = ["AvatarNetworks", "MethodSubject", "make_model", "feature_shape", "uses_template"]

AvatarNetworks = AvatarModel | PopModel
"""The shared networks of either method: same ``forward(posmaps, grid, g, p, M)`` and output."""
MethodSubject = SubjectData | PopSubjectData
"""A subject as either method sees it: same ``inputs(pose)``, ``base(pose)``, ``name``, ``points``, ``body``."""


def make_model(cfg: AvatarConfig) -> AvatarNetworks:
    """The shared networks of ``cfg.method``: :class:`AvatarModel` or :class:`fite.avatar.pop.PopModel`."""
    if cfg.method == "pop":
        return PopModel(cfg)
    return AvatarModel(cfg)


def feature_shape(cfg: AvatarConfig) -> tuple[int, ...]:
    """Per-subject geometric features: one vector per point (FITE), a feature map (POP)."""
    return (cfg.uv_size, cfg.uv_size) if cfg.method == "pop" else (cfg.num_points,)


def uses_template(cfg: AvatarConfig) -> bool:
    """Whether the method needs stage 0/1 (a skinning field and a template): POP works from the body."""
    return cfg.method != "pop"
