"""SNARF on the tiny body: the scan loss reaches the skinning network through the implicit gradient, and
a short joint training lowers the occupancy loss, pulls the learned weights to the body's and separates
points inside and outside a posed body better than the untrained field."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from fite.geometry.mesh import vertex_normals
from fite.geometry.occupancy import OccupancyQuery
from fite.template.config import TemplateConfig
from fite.template.correspondence import init_joint_indices
from fite.template.learned_skinning import weight_prior_loss
from fite.template.network import pose_condition
from fite.template.pool import TrainFrame
from fite.template.snarf import (
    SnarfModel,
    SnarfSettings,
    posed_logits,
    snarf_frames,
    snarf_step,
)
from fite.testing import tiny_body


def _frames(body, count: int = 4):
    g = torch.Generator().manual_seed(0)
    out = []
    for k in range(count):
        pose = torch.zeros(body.num_joints, 3, dtype=torch.float64)
        pose[1:] = 0.35 * torch.randn(body.num_joints - 1, 3, generator=g, dtype=torch.float64)
        v = body.posed_vertices(pose).detach().numpy().astype(np.float64)
        f = body.faces.numpy().astype(np.int64)
        out.append(TrainFrame(v, f, pose, torch.eye(4).repeat(body.num_joints, 1, 1), OccupancyQuery(v, f), f"f{k}"))
    return out


def test_occupancy_loss_reaches_the_skinning_network():
    """The scan BCE alone (no bootstrap) has a gradient in the skinning MLP: the implicit correspondence
    gradient is wired into the step, not only into the bootstrap's weight loss."""
    body = tiny_body()
    frames = _frames(body, 2)
    cfg = dataclasses.replace(TemplateConfig(), width=16, depth=2, skip_layer=1, batch_size=2, points_per_frame=60,
                              global_points_per_frame=10, max_iterations=20, hand_handling=False,
                              global_box="scaled")
    settings = SnarfSettings(skin_width=16, skin_depth=2)
    torch.manual_seed(0)
    model = SnarfModel(body.parents, cfg, settings, torch.zeros(3), 1.6)
    tf, _ = snarf_frames(body, frames, settings)
    cond = pose_condition(torch.stack([f.pose for f in tf])).float()
    init_idx = init_joint_indices(body.joint_names, cfg.init_joints)
    loss, parts = snarf_step(model, tf, [0, 1], cond, init_idx, cfg, torch.Generator().manual_seed(0))
    loss.backward()
    assert set(parts) == {"occ", "valid", "loss"} and 0 < parts["valid"] <= 1
    skin = torch.cat([p.grad.reshape(-1) for p in model.skinning.parameters()])
    assert torch.isfinite(skin).all() and float(skin.norm()) > 0


@pytest.mark.slow
def test_snarf_training_moves_towards_the_body():
    """75 bootstrap steps then 75 joint steps on the tiny body. The weight error is measured where the
    bootstrap ends (measured 0.010 with 1 thread, 0.007 with 2; untrained 0.45): after it the occupancy alone
    moves the weights, by an amount that depends on the thread count's rounding (0.04 with 2 threads,
    0.15 with 1 at step 150). The BCE falls by more than 85% and the posed accuracy beats the untrained
    all-inside sphere's 0.5. A short run: the template stays coarse."""
    from fite.template.snarf import SnarfTraining

    body = tiny_body()
    frames = _frames(body)
    cfg = dataclasses.replace(TemplateConfig(), width=32, depth=4, skip_layer=2, steps=150, batch_size=2,
                              points_per_frame=200, global_points_per_frame=25, local_sigma=0.02, lr=3e-3,
                              logit_scale=30.0, max_iterations=30, hand_handling=False,
                              global_box="scaled")
    settings = SnarfSettings(skin_width=32, skin_depth=3, bootstrap_steps=75, weight_prior_points=200)
    centre = torch.from_numpy(body.vertices.numpy().mean(0))
    tf, cp = snarf_frames(body, frames, settings)
    run = SnarfTraining.start(body, tf, cfg, settings, centre=centre, side=1.6,
                              generator=torch.Generator().manual_seed(1))
    rest = body.posed_vertices(cp).detach().float()

    def weight_error() -> float:
        with torch.no_grad():
            return float(weight_prior_loss(run.model.skinning, rest, body.weights.float()))

    untrained = weight_error()
    occ = [run.step_once()["occ"] for _ in range(settings.bootstrap_steps)]
    w_err = weight_error()
    assert w_err < 0.06 and w_err < 0.2 * untrained, (w_err, untrained)  # the bootstrap drew them to the body's
    occ += [run.step_once()["occ"] for _ in range(cfg.steps - settings.bootstrap_steps)]
    occ = np.array(occ)
    assert occ[-10:].mean() < 0.15 * occ[:5].mean(), (occ[:5], occ[-10:])
    model = run.model
    tf, _ = snarf_frames(body, frames, settings)
    fr = tf[0]
    n = vertex_normals(fr.v, fr.f)
    pick = np.random.default_rng(0).choice(len(fr.v), 300, replace=False)
    inside = torch.from_numpy(fr.v[pick] - 0.02 * n[pick]).float()
    outside = torch.from_numpy(fr.v[pick] + 0.02 * n[pick]).float()
    init_idx = init_joint_indices(body.joint_names, cfg.init_joints)
    cond = pose_condition(fr.pose[None]).float()
    li = posed_logits(model, inside, fr.B, cond, init_idx, cfg)
    lo = posed_logits(model, outside, fr.B, cond, init_idx, cfg)
    accuracy = 0.5 * ((li > 0).mean() + (lo < 0).mean())
    assert accuracy > 0.6, accuracy
