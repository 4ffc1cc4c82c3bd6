"""The POP baseline: its published constants, its forward against a hand computation, resumable
training on fite's loop, and the commands on a POP run end to end."""

from __future__ import annotations

import argparse
import dataclasses

import pytest
import torch

from fite import testing
from fite.avatar import config as C
from fite.avatar.commands import animate as animate_command
from fite.avatar.commands import fit as fit_command
from fite.avatar.commands import train as train_command
from fite.avatar.pop import PopModel, build_pop_subject, initial_feature_map
from fite.avatar.train import load_frames, train_avatar
from fite.cli import _common_parser
from fite.data import Subject
from fite.errors import ConfigError


def pop_config(**overrides) -> C.AvatarConfig:
    return dataclasses.replace(C.with_method(testing.avatar_config(), "pop"), uv_size=32, uv_query_size=32,
                               **overrides).validate()


def test_published_pop_constants_and_refusals():
    cfg = C.with_method(C.paper(), "pop")
    assert (cfg.method, cfg.uv_size, cfg.uv_query_size, cfg.residual_scaling, cfg.predeform) == \
        ("pop", 128, 256, 0.02, False)
    assert (cfg.c_pose, cfg.c_geom, cfg.nf, cfg.hidden, cfg.fit_init, cfg.fit_iterations) == (64, 64, 32, 256, "mean", 401)
    # what POP shares with FITE: losses, weights, schedules, optimiser, batch, epochs
    fite = C.paper()
    for key in ("w_s2m", "w_m2s", "w_normal", "w_rgl", "w_latent", "normal_start_epoch", "decay_start",
                "decay_every", "rise_every", "lr", "lr_geomfeat", "epochs", "batch_size", "feature_init_std"):
        assert getattr(cfg, key) == getattr(fite, key), key
    for bad in ({"predeform": True}, {"novelty_gate": True}, {"fit_init": "nearest"}, {"uv_query_size": 64}):
        with pytest.raises(ConfigError):
            dataclasses.replace(cfg, **bad).validate()
    with pytest.raises(ConfigError, match="method"):
        dataclasses.replace(fite, method="snarf").validate()


def test_forward_is_body_plus_rotated_scaled_residual(avatar_body):
    cfg = pop_config()
    sd = build_pop_subject("a", avatar_body, cfg)
    model = PopModel(cfg).eval()
    g = torch.randn(2, cfg.c_geom, cfg.uv_size, cfg.uv_size) * 0.01
    pose = torch.zeros(2, avatar_body.num_joints, 3)
    pose[1, 0] = torch.tensor([0.0, 1.2, 0.0])  # the whole body turned
    pose[1, 18] = torch.tensor([0.0, 0.0, -0.9])
    posmaps, grid, p, M = sd.inputs(pose)
    out = model(posmaps, grid, g, p, M)
    with torch.no_grad():  # the decoder's raw outputs, recomputed by hand
        maps = torch.cat([model.unet(posmaps[:, 0]), model.geom_conv(g)], 1)
        f = torch.nn.functional.grid_sample(maps, grid[:, 0, :, None], align_corners=False)[..., 0]
        uv = (grid[:, 0] + 1) / 2
        rows = torch.cat([f.transpose(1, 2), uv, torch.zeros_like(uv)], 2).reshape(-1, cfg.c_pose + cfg.c_geom + 4)
        r, n = (t.view(2, -1, 3) for t in model.decoder(rows))
    R = sd.uv.query_frames(pose)
    x_body, _ = sd.base(pose)
    torch.testing.assert_close(out.x_base, x_body)
    torch.testing.assert_close(out.x, x_body + 0.02 * torch.einsum("bnij,bnj->bni", R, r), atol=1e-6, rtol=0)
    torch.testing.assert_close(out.n, torch.nn.functional.normalize(torch.einsum("bnij,bnj->bni", R, n), dim=-1))
    # the input posmap does not see the root rotation; the points do
    torch.testing.assert_close(posmaps[1, :, :, :, :].abs().sum() > 0, torch.tensor(True))
    turned = pose.clone()
    turned[1, 0] = 0.0
    torch.testing.assert_close(sd.inputs(turned)[0], posmaps)
    assert not torch.allclose(sd.inputs(turned)[2], p)


def test_resume_is_bitwise_and_training_fits(tmp_path, tiny_subjects):
    from fite.avatar.losses import nearest_indices
    from fite.avatar.model import prepare_inputs

    cfg = pop_config(epochs=15, checkpoint_every=25, lr=1e-3, lr_geomfeat=1e-3)  # 4 steps/epoch → 60 steps
    subjects = [Subject(p) for p in tiny_subjects]
    datas = [build_pop_subject(s.name, s.body, cfg) for s in subjects]
    frames = [f for i, s in enumerate(subjects) for f in load_frames(s, i, cfg)]
    full = train_avatar(datas, frames, cfg, run_dir=tmp_path / "full", seed=2)
    part = train_avatar(datas, frames, cfg, run_dir=tmp_path / "part", seed=2, stop_after=30)
    res = train_avatar(datas, frames, cfg, run_dir=tmp_path / "part", seed=2, resume=True)
    assert res.step == full.step == 60 and part.step == 30
    for (k, a), (_, b) in zip(full.model.state_dict().items(), res.model.state_dict().items(), strict=True):
        assert torch.equal(a, b), k
    assert torch.equal(full.features.g, res.features.g) and full.features.g.shape == (2, cfg.c_geom, 32, 32)
    # the scans are the body pushed out by 1 and 3 cm: the trained points are far closer than the body
    ids = [f.subject_id for f in frames]
    with torch.no_grad():
        posmaps, grid, p, M = prepare_inputs(datas, ids, torch.stack([f.pose for f in frames]))
        out = full.model.eval()(posmaps, grid, full.features(torch.tensor(ids)), p, M)

    def s2m(x):
        return sum(float(((f.points - x[i][nearest_indices(f.points, x[i])]) ** 2).sum(-1).mean())
                   for i, f in enumerate(frames)) / len(frames)

    assert s2m(out.x) < 0.7 * s2m(out.x_base)
    torch.testing.assert_close(initial_feature_map(full.features.g, "mean"), full.features.g.detach().mean(0))


def _run(mod, argv):
    p = argparse.ArgumentParser(parents=[_common_parser()])
    mod.add_arguments(p)
    return mod.run(p.parse_args(argv))


def test_cli_pop_run_train_animate_fit(tmp_path, tiny_subjects, subject_factory, avatar_body, capsys):
    # FITE's settings file with --method pop: POP's constants replace FITE's where they differ
    run = tmp_path / "runs" / "pop"
    argv = [str(run), "--subjects", *map(str, tiny_subjects), "--method", "pop", "--config",
            testing.config_file("avatar"), "--set", "uv_size=32", "--set", "uv_query_size=32"]
    assert _run(train_command, argv) == 0
    out = capsys.readouterr().out
    assert "method pop" in out and "valid pixels of the 32² query grid" in out
    assert (run / "report" / "uv_layout.png").is_file()
    cfg, fite = C.load_config(run / "config.yaml")[0], testing.avatar_config()
    assert (cfg.method, cfg.predeform, cfg.residual_scaling, cfg.nf, cfg.epochs) == ("pop", False, 0.02, 2 * fite.nf,
                                                                                    fite.epochs)
    # the run's own config.yaml as --config keeps POP's settings (nf is not doubled twice)
    again = tmp_path / "runs" / "pop2"
    assert _run(train_command, [str(again), "--subjects", *map(str, tiny_subjects), "--method", "pop",
                                "--config", str(run / "config.yaml"), "--epochs", "1"]) == 0
    assert C.load_config(again / "config.yaml")[0].nf == cfg.nf
    assert _run(animate_command, [str(run), "--subject", "a"]) == 0
    assert sorted(p.name for p in (run / "outputs" / "animate-a").glob("*.ply"))[:1] == ["frame-00000.ply"]
    new = subject_factory(tmp_path / "data" / "c", avatar_body, seed=5, offset=0.02)
    scan = next((new / "train").glob("*.npz"))
    assert _run(fit_command, [str(run), "--subject", str(new), "--scan", str(scan)]) == 0
    assert (run / "fits" / "c" / "features.pt").is_file()
    # resuming a POP run as fite is refused
    with pytest.raises(ConfigError, match="method pop"):
        _run(train_command, [str(run), "--resume", "--method", "fite"])
