"""The pose-novelty gate: frame selection, spacing, gate values, the gated forward and the CLI switch."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from fite import testing
from fite.avatar import io
from fite.avatar.model import AvatarModel, local_transforms
from fite.avatar.novelty import (
    NoveltyReference,
    _leave_one_out_spacing,
    build_reference,
    gate_weights,
    gated_outputs,
    select_frames,
)
from fite.data import Subject
from fite.errors import ConfigError
from fite.testing import random_pose


def test_select_frames_spreads_and_keeps_all_when_few():
    torch.manual_seed(0)
    poses = torch.zeros(10, 4, 3)
    poses[5:, 2, 0] = 1.0  # two clusters of identical poses
    assert torch.equal(select_frames(poses, 20), torch.arange(10))
    sel = select_frames(poses, 2)
    assert sel.tolist()[0] == 0 and sel.tolist()[1] >= 5  # the second pick is in the other cluster


def test_spacing_is_median_leave_one_out_distance():
    # one point, frames on a line at 0, 1, 3, 7: nearest-other distances 1, 1, 2, 4 → median 1.5
    z = torch.tensor([0.0, 1.0, 3.0, 7.0]).reshape(4, 1, 1)
    torch.testing.assert_close(_leave_one_out_spacing(z), torch.tensor([1.5]))
    with pytest.raises(ConfigError, match="at least 2"):
        _leave_one_out_spacing(z[:1])


def test_gate_weights_analytic():
    ref = NoveltyReference(z=torch.tensor([[[0.0, 0.0]], [[1.0, 0.0]]]), residual=torch.zeros(2, 1, 3),
                           normal=torch.zeros(2, 1, 3), spacing=torch.tensor([1.0]))
    z = torch.tensor([[[1.0, 0.0]], [[1.0, 1.5]], [[1.0, 1.25]], [[0.0, -5.0]]])  # (B=4, N=1, C=2)
    rho, gamma, nearest = gate_weights(z, ref, 1.0, 2.0)
    torch.testing.assert_close(rho[:, 0], torch.tensor([0.0, 1.5, 1.25, 5.0]))
    # smoothstep of (2 − ρ) / (2 − 1): 1, 0.5, 0.84375, 0
    torch.testing.assert_close(gamma[:, 0], torch.tensor([1.0, 0.5, 0.84375, 0.0]))
    assert nearest[:, 0].tolist() == [1, 1, 1, 0]


def test_gated_outputs_fallbacks():
    ref = NoveltyReference(z=torch.tensor([[[0.0]], [[10.0]]]), residual=torch.tensor([[[1.0, 0, 0]], [[3.0, 0, 0]]]),
                           normal=torch.tensor([[[0, 1.0, 0]], [[0, 0, 1.0]]]), spacing=torch.tensor([1.0]))
    r, n = torch.full((1, 1, 3), 7.0), torch.full((1, 1, 3), 5.0)
    far = torch.tensor([[[-100.0]]])
    rg, ng, _, gamma = gated_outputs(r, n, far, ref, low=1.0, high=2.0, fallback="nearest")
    assert float(gamma) == 0.0
    torch.testing.assert_close(rg, ref.residual[0:1])
    torch.testing.assert_close(ng, ref.normal[0:1])
    rg, _, _, _ = gated_outputs(r, n, far, ref, low=1.0, high=2.0, fallback="mean")
    torch.testing.assert_close(rg, torch.tensor([[[2.0, 0, 0]]]))
    # range: each component clamped to [min, max] over the training frames at that point
    r = torch.tensor([[[7.0, -1.0, 0.0]]])
    n = torch.tensor([[[0.0, 0.5, -2.0]]])
    rg, ng, _, _ = gated_outputs(r, n, far, ref, low=1.0, high=2.0, fallback="range")
    torch.testing.assert_close(rg, torch.tensor([[[3.0, 0.0, 0.0]]]))
    torch.testing.assert_close(ng, torch.tensor([[[0.0, 0.5, 0.0]]]))
    inside = torch.tensor([[[2.5, 0.0, 0.0]]])  # inside the range: kept even with the gate closed
    torch.testing.assert_close(gated_outputs(inside, n, far, ref, low=1.0, high=2.0, fallback="range")[0], inside)
    half = torch.tensor([[[8.5]]])  # novelty 1.5 from the frame at 10: gamma 0.5, halfway to the clamp
    rg, _, _, gamma = gated_outputs(r, n, half, ref, low=1.0, high=2.0, fallback="range")
    assert float(gamma) == 0.5
    torch.testing.assert_close(rg, torch.tensor([[[5.0, -0.5, 0.0]]]))
    near = torch.tensor([[[10.0]]])
    rg, ng, _, _ = gated_outputs(r, n, near, ref, low=1.0, high=2.0)
    torch.testing.assert_close(rg, r) and torch.testing.assert_close(ng, n)
    rg, ng, _, _ = gated_outputs(r, n, far, ref, low=1.0, high=2.0, fallback="base")
    torch.testing.assert_close(rg, torch.zeros(1, 1, 3))
    torch.testing.assert_close(ng, torch.tensor([[[0.0, 0.5, 0.5]]]))
    rg, _, _, _ = gated_outputs(r, n, half, ref, low=1.0, high=2.0, fallback="base")
    torch.testing.assert_close(rg, 0.5 * r)
    with pytest.raises(ConfigError, match="fallback"):
        gated_outputs(r, n, near, ref, low=1.0, high=2.0, fallback="zero")


def _subject(tiny_subjects, cfg):
    s = Subject(tiny_subjects[0])
    return io.subject_data(s.name, s.body, io.load_subject_template(s, cfg, stand_in=True), cfg)


def test_forward_is_unchanged_at_training_poses_and_falls_back_far_away(tiny_subjects, tiny_cfg):
    cfg = dataclasses.replace(tiny_cfg, novelty_gate=True, novelty_low=1.0, novelty_high=2.0,
                              novelty_fallback="nearest")
    torch.manual_seed(0)
    model = AvatarModel(cfg).eval()
    sd = _subject(tiny_subjects, cfg)
    g = torch.randn(cfg.c_geom, cfg.num_points) * 0.1
    rng = np.random.default_rng(3)
    J = sd.body.num_joints
    poses = sd.body.tpose.float() + random_pose(J, batch=4, scale=0.3, rng=rng).float()
    ref = build_reference(model, g, sd, poses)
    assert ref.z.shape == (4, cfg.num_points, cfg.c_pose) and (ref.spacing > 0).all()

    def run(pose, reference):
        posmaps = sd.posmap.posmaps(pose[None])
        M = local_transforms(sd, pose[None])
        with torch.no_grad():
            return model(posmaps, sd.grid[None], g[None], sd.points[None], M, reference=reference)

    for k in range(4):  # a training pose: novelty 0, the published forward exactly
        a, b = run(poses[k], None), run(poses[k], ref)
        torch.testing.assert_close(b.x, a.x, atol=1e-6, rtol=0)
        assert float(b.novelty.max()) < 1e-3 and float(b.gate.min()) == 1.0
    wild = sd.body.tpose.float() + random_pose(J, scale=2.5, rng=rng).float()
    out = run(wild, ref)
    closed = out.gate == 0
    assert closed.float().mean() > 0.1  # a wild pose closes the gate on part of the body
    # where it is closed, the residual is the nearest training frame's, rotated into this pose
    with torch.no_grad():
        z = model.pose_features(sd.posmap.posmaps(wild[None]), sd.grid[None]).transpose(1, 2)
    _, _, nearest = gate_weights(z, ref, cfg.novelty_low, cfg.novelty_high)
    R = local_transforms(sd, wild[None])[..., :3, :3]
    cols = torch.arange(cfg.num_points)
    r_fb = ref.residual[nearest[0], cols]
    expect = cfg.residual_scaling * (R[0] @ r_fb[..., None])[..., 0]
    torch.testing.assert_close(out.residual[0][closed[0]], expect[closed[0]], atol=1e-6, rtol=0)


def test_cli_gate_switch_and_refused_overrides(tmp_path, tiny_subjects, subject_factory):
    import argparse

    from fite.avatar.commands import animate as animate_command
    from fite.avatar.commands import evaluate as evaluate_command
    from fite.avatar.commands import fit as fit_command
    from fite.avatar.commands import train as train_command
    from fite.avatar.run import load_run
    from fite.cli import _common_parser

    def run(mod, argv):
        p = argparse.ArgumentParser(parents=[_common_parser()])
        mod.add_arguments(p)
        return mod.run(p.parse_args(argv))

    r = tmp_path / "runs" / "r"
    assert run(train_command, [str(r), "--subjects", *map(str, tiny_subjects), "--config", testing.config_file("avatar"), "--stand-in",
                               "--no-progress", "--set", "novelty_gate=true"]) == 0
    cfg, _, _, _, datas = load_run(r)
    assert cfg.novelty_gate and all(d.novelty is not None and d.novelty.num_frames == 4 for d in datas)
    cfg, _, _, _, datas = load_run(r, overrides=["novelty_gate=false"])
    assert not cfg.novelty_gate and all(d.novelty is None for d in datas)
    with pytest.raises(ConfigError, match="fixed by training"):
        load_run(r, overrides=["num_points=10"])
    assert run(evaluate_command, [str(r), "--frames", "1", "--poisson-depth", "6", "--samples", "2000",
                                  "--no-progress", "--set", "novelty_gate=false"]) == 0
    # a fitted outfit gets a reference from the run's training poses through its own template
    new = subject_factory(tmp_path / "data" / "c", Subject(tiny_subjects[0]).body, seed=5, offset=0.02)
    assert run(fit_command, [str(r), "--subject", str(new), "--scan", str(new / "train" / "0000.npz"),
                             "--stand-in", "--no-progress", "--no-animate"]) == 0
    assert run(animate_command, [str(r), "--subject", "c", "--out", str(tmp_path / "c"), "--no-progress",
                                 "--no-gif"]) == 0
    assert (tmp_path / "c" / "frame-00000.ply").is_file()


def test_template_output_normals_keep_the_points_and_take_the_base_normals(tiny_subjects, tiny_cfg):
    """``output_normals="template"``: the same predicted points, and the template's normals posed by
    each point's LBS rotation (the base's) instead of the normal head's; ``blend``: their bisector."""
    from fite.avatar.animate import predict
    from fite.avatar.model import base_output

    torch.manual_seed(0)
    model = AvatarModel(tiny_cfg).eval()
    sd = _subject(tiny_subjects, tiny_cfg)
    g = torch.randn(tiny_cfg.c_geom, tiny_cfg.num_points) * 0.1
    J = sd.body.num_joints
    poses = sd.body.tpose.float() + random_pose(J, batch=3, scale=0.4, rng=np.random.default_rng(5)).float()
    transl = torch.tensor([[0.0, 0.1, 0.0]]).expand(3, 3)
    head = predict(model, g, sd, poses, transl)
    model.cfg = dataclasses.replace(tiny_cfg, output_normals="template")
    tpl = predict(model, g, sd, poses, transl)
    torch.testing.assert_close(tpl.x, head.x)
    torch.testing.assert_close(tpl.n, base_output(sd, poses)[1])
    assert not torch.allclose(tpl.n, head.n, atol=1e-2)
    model.cfg = dataclasses.replace(tiny_cfg, output_normals="blend")
    mid = predict(model, g, sd, poses, transl)
    torch.testing.assert_close(mid.x, head.x)
    torch.testing.assert_close(mid.n.norm(dim=-1), torch.ones(mid.n.shape[:2]))
    # the bisector: equal angles to both unit normals
    torch.testing.assert_close((mid.n * head.n).sum(-1), (mid.n * tpl.n).sum(-1), atol=1e-5, rtol=0)
    with pytest.raises(ConfigError, match="output_normals"):
        dataclasses.replace(tiny_cfg, output_normals="mesh").validate()
