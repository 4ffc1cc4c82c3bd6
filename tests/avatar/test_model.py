"""Local transformations vs a per-point loop, the forward of §4.5, and the losses vs brute force."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fite.avatar.io import standin_template, subject_data
from fite.avatar.losses import avatar_losses, loss_weights, nearest_indices, point_losses
from fite.avatar.model import AvatarModel, base_output, local_transforms, prepare_inputs
from fite.body import forward_kinematics
from fite.testing import avatar_config as tiny
from fite.testing import random_pose

ATOL_F32 = 2e-5  # float32 through chained 4×4 products


def _subject(body, cfg):
    return subject_data("a", body, standin_template(body, cfg.num_points), cfg)


def test_local_transforms_match_per_point_loop(avatar_body):
    cfg = tiny()
    sd = _subject(avatar_body, cfg)
    pose = random_pose(avatar_body.num_joints, batch=2, scale=0.5).float()
    M = local_transforms(sd, pose)
    assert M.shape == (2, cfg.num_points, 4, 4)
    A = forward_kinematics(pose.double(), avatar_body.joints.double(), avatar_body.parents).A
    pc = avatar_body.canonical_pose(15.0).double()
    Ac = forward_kinematics(pc[None], avatar_body.joints.double(), avatar_body.parents).A[0]
    w = sd.weights.double()
    for b in range(2):
        for k in range(0, cfg.num_points, 37):
            Tp = sum(w[k, j] * A[b, j] for j in range(avatar_body.num_joints))
            Tc = sum(w[k, j] * Ac[j] for j in range(avatar_body.num_joints))
            ref = Tp @ torch.linalg.inv(Tc)
            torch.testing.assert_close(M[b, k].double(), ref, atol=ATOL_F32, rtol=0)


def test_forward_shapes_and_zero_residual_is_base(avatar_body):
    cfg = tiny()
    sd = _subject(avatar_body, cfg)
    torch.manual_seed(0)
    model = AvatarModel(cfg)
    pose = random_pose(avatar_body.num_joints, batch=2, scale=0.5).float()
    posmaps, grid, p, M = prepare_inputs([sd], [0, 0], pose)
    assert posmaps.shape == (2, 4, 3, 32, 32) and grid.shape == (2, 4, cfg.num_points, 2)
    g = torch.randn(2, cfg.c_geom, cfg.num_points) * 0.01
    out = model(posmaps, grid, g, p, M)
    for t in (out.x, out.n, out.x_base, out.residual, out.delta):
        assert t.shape == (2, cfg.num_points, 3) and t.dtype == torch.float32
    torch.testing.assert_close(out.n.norm(dim=-1), torch.ones(2, cfg.num_points))
    # With the corrector and the residual head zeroed, the output is the published "base".
    with torch.no_grad():
        model.decoder.residual_head[-1].weight.zero_()
        model.decoder.residual_head[-1].bias.zero_()
        model.corrector.net[-1].weight.zero_()
        model.corrector.net[-1].bias.zero_()
    out = model(posmaps, grid, g, p, M)
    xb, _ = base_output(sd, pose)
    torch.testing.assert_close(out.x, xb, atol=ATOL_F32, rtol=0)
    # The residual is rotated by R and then scaled by 0.01 (method §4.5).
    r = torch.tensor([1.0, -2.0, 0.5])
    with torch.no_grad():
        model.decoder.residual_head[-1].bias.copy_(r)
    out = model(posmaps, grid, g, p, M)
    ref = cfg.residual_scaling * (M[..., :3, :3] @ r)
    torch.testing.assert_close(out.residual, ref, atol=ATOL_F32, rtol=0)


def _brute(x, n, gt, gt_n):
    d = ((gt[:, None] - x[None]) ** 2).sum(-1)  # (M, P)
    s2m = d.min(1).values.mean()
    j = d.argmin(0)  # nearest GT of each prediction
    m2s = (((gt[j] - x) * gt_n[j]).sum(-1) ** 2).mean()
    normal = (n - gt_n[j]).abs().mean()
    return s2m, m2s, normal


def test_point_losses_vs_brute_force_values_and_gradients():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(200, 3, generator=g, dtype=torch.float64, requires_grad=True)
    n = torch.nn.functional.normalize(torch.randn(200, 3, generator=g, dtype=torch.float64), dim=-1)
    gt = torch.randn(150, 3, generator=g, dtype=torch.float64)
    gt_n = torch.nn.functional.normalize(torch.randn(150, 3, generator=g, dtype=torch.float64), dim=-1)
    t = point_losses(x, n, gt, gt_n)
    s2m, m2s, normal = _brute(x, n, gt, gt_n)
    torch.testing.assert_close(t.s2m / 150, s2m)
    torch.testing.assert_close(t.m2s / 200, m2s)
    torch.testing.assert_close(t.normal / 600, normal)
    ga = torch.autograd.grad(t.s2m / 150 + t.m2s / 200, x)[0]
    gb = torch.autograd.grad(s2m + m2s, x)[0]
    torch.testing.assert_close(ga, gb)
    # KD-tree indices equal brute-force argmin.
    assert torch.equal(nearest_indices(gt, x), ((gt[:, None] - x[None]) ** 2).sum(-1).argmin(1))


def test_loss_weights_schedule():
    cfg = tiny()
    import dataclasses

    cfg = dataclasses.replace(cfg, normal_start_epoch=250, decay_start=250, decay_every=400,
                              rise_every=400)
    assert loss_weights(0, cfg) == (1e-6, 2000.0)
    assert loss_weights(249, cfg) == (1e-6, 2000.0)
    assert loss_weights(400, cfg) == (1.0, 2000.0)  # published: constant w_rgl, step normal
    w_n, w_r = loss_weights(650, cfg)
    assert abs(w_n - 1.05) < 1e-12 and abs(w_r - 2000 * 0.85) < 1e-9


def test_avatar_losses_total_is_weighted_sum(avatar_body):
    cfg = tiny()
    sd = _subject(avatar_body, cfg)
    torch.manual_seed(0)
    model = AvatarModel(cfg)
    pose = random_pose(avatar_body.num_joints, batch=2, scale=0.5).float()
    posmaps, grid, p, M = prepare_inputs([sd], [0, 0], pose)
    g = torch.randn(2, cfg.c_geom, cfg.num_points) * 0.01
    out = model(posmaps, grid, g, p, M)
    scans = [(out.x[b].detach() + 0.01, out.n[b].detach()) for b in range(2)]
    t = avatar_losses(out, g, scans, cfg, epoch=5)
    w_n, w_r = loss_weights(5, cfg)
    ref = (cfg.w_s2m * t.s2m + cfg.w_m2s * t.m2s + w_n * t.normal + w_r * t.rgl
           + cfg.w_latent * t.latent + w_r / 5 * t.predef)
    torch.testing.assert_close(t.total, ref)
    torch.testing.assert_close(t.latent, (g**2).mean())


def _train(paths, cfg, run_dir):
    from fite.avatar.run import subject_datas
    from fite.avatar.train import load_frames, train_avatar

    subjects, datas = subject_datas([str(p) for p in paths], cfg, True, 0)
    frames = [f for i, s in enumerate(subjects) for f in load_frames(s, i, cfg)]
    return train_avatar(datas, frames, cfg, run_dir=run_dir, seed=0)


def test_bfloat16_training_follows_float32(tiny_subjects, tiny_cfg, tmp_path):
    """``train_precision="bfloat16"`` (autocast forward, float32 losses) trains the same networks: the
    loss history stays within bfloat16's precision of float32's."""
    import dataclasses

    ref = np.array([h[2] for h in _train(tiny_subjects, tiny_cfg, tmp_path / "f32").history])
    low = np.array([h[2] for h in _train(tiny_subjects, dataclasses.replace(tiny_cfg, train_precision="bfloat16"),
                                         tmp_path / "bf16").history])
    assert np.all(np.isfinite(low))
    np.testing.assert_allclose(low, ref, rtol=0.05)
    assert not np.array_equal(low, ref)  # the autocast really ran


@pytest.mark.slow
def test_compiled_training_is_float32_and_saves_plain_modules(tiny_subjects, tiny_cfg, tmp_path):
    """``compile`` (torch.compile; minutes of compilation on a CPU) trains the same networks up to kernel
    rounding, and the checkpoints keep the plain modules' keys."""
    import dataclasses

    from fite.avatar import io

    ref = np.array([h[2] for h in _train(tiny_subjects, tiny_cfg, tmp_path / "f32").history])
    comp = _train(tiny_subjects, dataclasses.replace(tiny_cfg, compile=True), tmp_path / "compiled").history
    np.testing.assert_allclose(np.array([h[2] for h in comp]), ref, rtol=1e-4)
    blob = io.load_checkpoint(io.latest_checkpoint(tmp_path / "compiled"))
    assert not any(k.startswith("_orig_mod") for k in blob["model"])
