"""Stage 2 on two CPU ranks (gloo): equal to one process with the same global batch, resumable
bitwise, cross-rank batch norm against autograd, and a dead rank that does not hang the other."""

from __future__ import annotations

import time

import pytest
import torch

from fite.avatar import io
from fite.avatar.run import subject_datas
from fite.avatar.train import load_frames, train_avatar
from fite.testing import avatar_config, train_ranks


def _single(paths, cfg, run_dir, seed=0):
    subjects, datas = subject_datas([str(p) for p in paths], cfg, True, seed)
    frames = [f for i, s in enumerate(subjects) for f in load_frames(s, i, cfg, seed=seed)]
    return train_avatar(datas, frames, cfg, run_dir=run_dir, seed=seed)


def _final(run_dir):
    return io.load_checkpoint(io.latest_checkpoint(run_dir))


@pytest.fixture
def cfg():
    # 2 subjects × 4 frames, global batch 4 → 2 steps per epoch; 10 epochs = 20 steps
    return avatar_config(batch_size=4, epochs=10, checkpoint_every=6, normal_start_epoch=5, decay_start=5)


def test_two_ranks_equal_one_process(tmp_path, tiny_subjects, cfg):
    """Global batch 4 on 2 ranks against 1 process with batch 4, 20 steps, both at 1 thread per process.

    Weights agree within 2e-5 (measured 8.9e-6) and the predictions within 5e-5 m (measured 1.4e-5 m; one
    process at 1 against 2 threads: 1.8e-5 m). Biases are only bounded by steps × lr: those feeding a batch
    norm (and the U-Nets' output biases, a per-channel constant the decoder's first batch norm removes)
    have a true gradient of 0, and Adam turns the rounding noise of any summation order into ±lr steps;
    they do not change the output (nor do the running means that follow them)."""
    from fite.avatar.methods import make_model
    from fite.avatar.model import prepare_inputs

    assert train_ranks(2, tiny_subjects, cfg, tmp_path / "ddp") == [0, 0]
    ddp = _final(tmp_path / "ddp")
    one = _single(tiny_subjects, cfg, tmp_path / "one")
    assert ddp["step"] == one.step == 20
    for k, v in one.model.state_dict().items():
        d = float((ddp["model"][k].float() - v.float()).abs().max()) if v.numel() else 0.0
        null = k.endswith(("bias", "running_mean"))  # a batch norm's running mean follows the bias before it
        bound = 20 * cfg.lr * 1.01 if null else 2e-5 if k.endswith("weight") else 1e-4
        assert d <= bound, (k, d)
    assert float((ddp["features"] - one.features.g.detach()).abs().max()) <= 2e-5
    model = make_model(cfg)
    model.load_state_dict(ddp["model"])
    subjects, datas = subject_datas([str(p) for p in tiny_subjects], cfg, True, 0)
    frames = [f for i, s in enumerate(subjects) for f in load_frames(s, i, cfg)]
    ids = [f.subject_id for f in frames]
    with torch.no_grad():
        posmaps, grid, p, M = prepare_inputs(datas, ids, torch.stack([f.pose for f in frames]))
        a = one.model.eval()(posmaps, grid, one.features.g[ids], p, M)
        b = model.eval()(posmaps, grid, ddp["features"][ids], p, M)
    assert float((a.x - b.x).abs().max()) <= 5e-5
    # the logged losses are the global batch's: equal to the one process's to rounding
    torch.testing.assert_close(torch.as_tensor(ddp["history"]).double(), torch.tensor(one.history).double(), rtol=1e-4,
                               atol=1e-9)


@pytest.mark.slow  # three 2-rank runs, ~45 s
def test_killed_ranks_resume_bitwise(tmp_path, tiny_subjects, cfg):
    assert train_ranks(2, tiny_subjects, cfg, tmp_path / "full") == [0, 0]
    assert train_ranks(2, tiny_subjects, cfg, tmp_path / "part", stop_after=9) == [0, 0]  # after the step-6 save
    assert io.latest_checkpoint(tmp_path / "part").name == "step-000000006.pt"
    assert train_ranks(2, tiny_subjects, cfg, tmp_path / "part", resume=True) == [0, 0]
    a, b = _final(tmp_path / "full"), _final(tmp_path / "part")
    assert a["step"] == b["step"] == 20
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert torch.equal(a["features"], b["features"])


@pytest.mark.slow  # waits out the collective timeout
def test_a_dead_rank_stops_the_other(tmp_path, tiny_subjects, cfg):
    t0 = time.perf_counter()
    codes = train_ranks(2, tiny_subjects, cfg, tmp_path / "dead", fail_at=8, timeout_s=90)
    assert codes[1] == 3 and codes[0] not in (0, None)  # rank 0 stopped on its own: no hang
    assert time.perf_counter() - t0 < 80
    assert io.latest_checkpoint(tmp_path / "dead").name == "step-000000006.pt"  # resumable
    assert train_ranks(2, tiny_subjects, cfg, tmp_path / "dead", resume=True) == [0, 0]
    assert _final(tmp_path / "dead")["step"] == 20


def test_batch_must_divide_over_ranks():
    from fite._util.distributed import DistContext, local_slice
    from fite.errors import ConfigError

    ctx = DistContext(rank=1, world=2, local_rank=1, backend="gloo")
    assert local_slice([0, 1, 2, 3], ctx) == [2, 3]
    with pytest.raises(ConfigError, match="not divisible by the 2 ranks"):
        local_slice([0, 1, 2], ctx)


def test_cross_rank_batchnorm_single_rank_matches_batchnorm(tmp_path):
    """With a world of one, the cross-rank layer is ordinary batch norm: values, gradients, running stats."""
    import torch.distributed as dist

    from fite._util.distributed import convert_batchnorm
    from fite.testing import free_port

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{free_port()}", rank=0, world_size=1)
    try:
        for shape, bn in (((64, 5), torch.nn.BatchNorm1d(5)), ((3, 4, 6, 6), torch.nn.BatchNorm2d(4, affine=False))):
            torch.manual_seed(0)
            ref = torch.nn.Sequential(bn)
            if bn.affine:
                with torch.no_grad():
                    bn.weight.uniform_(0.5, 1.5)
                    bn.bias.uniform_(-0.5, 0.5)
            mine = convert_batchnorm(torch.nn.Sequential(type(bn)(bn.num_features, affine=bn.affine)))
            mine.load_state_dict(ref.state_dict())
            x = torch.randn(*shape, dtype=torch.float64).float().requires_grad_()
            x2 = x.detach().clone().requires_grad_()
            w = torch.randn(*shape)
            (ref(x) * w).sum().backward()
            (mine(x2) * w).sum().backward()
            torch.testing.assert_close(x2.grad, x.grad, rtol=1e-4, atol=1e-5)
            for (k, a), (_, b) in zip(ref.state_dict().items(), mine.state_dict().items(), strict=True):
                torch.testing.assert_close(b.float(), a.float(), rtol=1e-5, atol=1e-6, msg=k)
            if bn.affine:
                torch.testing.assert_close(mine[0].weight.grad, bn.weight.grad, rtol=1e-4, atol=1e-5)
    finally:
        dist.destroy_process_group()


def test_cli_nproc_launches_torchrun(tmp_path, tiny_subjects):
    import os
    import subprocess
    import sys

    from fite import testing

    run = tmp_path / "runs" / "r"
    base = [sys.executable, "-m", "fite", "train", str(run), "--subjects", *map(str, tiny_subjects), "--stand-in",
            "--config", testing.config_file("avatar"), "--no-progress", "--nproc", "2"]
    env = {**os.environ, "FITE_DIST_TIMEOUT": "30"}
    res = subprocess.run([*base, "--set", "batch_size=4", "--epochs", "2"], capture_output=True, text=True,
                         env=env, timeout=240)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.count("fite train: settings") == 1 and "2 ranks (gloo)" in res.stdout  # rank 0 alone speaks
    assert io.latest_checkpoint(run).name == "step-000000004.pt"
    assert len((run / "log.jsonl").read_text().splitlines()) == 4
    bad = subprocess.run([*base, "--set", "batch_size=3", "--fresh"], capture_output=True, text=True, env=env,
                         timeout=240)
    assert bad.returncode == 2 and "not divisible by the 2 ranks" in bad.stderr  # refused before torchrun
    assert len(bad.stderr.strip().splitlines()) == 1 and io.latest_checkpoint(run).name == "step-000000004.pt"
