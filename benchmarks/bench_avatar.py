"""Stage 2 point avatar: training step time and inference frames/s at 50k points, per preset and method.

Subject: the SMPL-like test body with a stand-in template (canonical minimal body, area-uniform
points); for ``--methods pop`` the same body with its xatlas UV layout, whose valid query pixels are
POP's points (their count is in the size column; compare per point). Cases per preset (``paper``,
``cpu-small``):
  - ``train step (B=4)``: posmap gather + forward + losses + backward + Adam, at the preset's own
    posmap size and point count (``items_per_s`` = frames per second);
  - ``infer batched (B=4)`` vs ``infer per-frame`` (naive): eval-mode forward at 50k points;
  - ``nn kdtree`` vs ``nn cdist-chunked`` (naive): the nearest-neighbour indices of the two
    Chamfer directions for 50k predicted and 40k scan points.
Median of ``--repeats`` (default 5; ``--quick`` 2 and cpu-small only) after one warm-up;
``--threads N`` sets torch's thread count (default 2). Other jobs on the machine add noise.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import torch
from torch import Tensor

sys.path.insert(0, str(Path(__file__).parent))
from _common import print_header, row, time_median  # noqa: E402

from fite import runtime  # noqa: E402
from fite.avatar.config import preset, with_method  # noqa: E402
from fite.avatar.io import standin_template, subject_data  # noqa: E402
from fite.avatar.losses import avatar_losses, nearest_indices, nearest_indices_cdist  # noqa: E402
from fite.avatar.model import prepare_inputs  # noqa: E402
from fite.avatar.train import new_state  # noqa: E402
from fite.testing import random_pose, smpl_like_body  # noqa: E402

INFER_POINTS = 50_000


def _subject(body, cfg):
    return subject_data("bench", body, standin_template(body, cfg.num_points), cfg)


def _train_step_seconds(cfg, sd, state, poses, scans, repeats: int) -> float:
    """Median seconds of one training step (posmaps, forward, losses, backward, Adam) on one subject."""
    ids = torch.zeros(len(poses), dtype=torch.long)

    def step():
        posmaps, grid, p, M = prepare_inputs([sd], ids.tolist(), poses)
        g = state.features(ids)
        out = state.model(posmaps, grid, g, p, M)
        t = avatar_losses(out, g, scans, cfg, 0)
        state.optimiser.zero_grad()
        t.total.backward()
        state.optimiser.step()

    state.model.train()
    return time_median(step, repeats=repeats)


def _infer_rows(label: str, size: str, model, sd, g, poses, repeats: int) -> list[str]:
    """Eval-mode forward of 4 poses, one at a time (naive) and as one batch; ``g`` is (1, C, ...)."""
    model.eval()

    @torch.no_grad()
    def infer(batch):
        for i in range(0, 4, batch):
            posmaps, grid, p, M = prepare_inputs([sd], [0] * batch, poses[i:i + batch])
            model(posmaps, grid, g.expand(batch, *g.shape[1:]), p, M)

    naive = time_median(lambda: infer(1), repeats=repeats)
    fast = time_median(lambda: infer(4), repeats=repeats)
    return [row("avatar", f"{label}: infer per-frame", size, "cpu", naive, 4, None),
            row("avatar", f"{label}: infer batched (B=4)", size, "cpu", fast, 4, naive)]


def _noisy_scans(points: Tensor, normals: Tensor | None, batch: int, scan_n: int) -> list[tuple[Tensor, Tensor]]:
    """``batch`` scans of ``scan_n`` points drawn from ``points`` plus 1 cm noise (random normals where
    ``normals`` is None or too short)."""
    scans = []
    for _ in range(batch):
        x = points[torch.randint(len(points), (scan_n,))] + 0.01 * torch.randn(scan_n, 3)
        n = normals[:scan_n] if normals is not None and scan_n <= len(normals) else \
            torch.nn.functional.normalize(torch.randn(scan_n, 3), dim=-1)
        scans.append((x, n))
    return scans


def bench_preset(name: str, repeats: int, body) -> list[str]:
    cfg = preset(name)
    sd = _subject(body, cfg)
    state = new_state(cfg, 1, seed=0)
    B = cfg.batch_size
    poses = random_pose(body.num_joints, batch=B, scale=0.5).float()
    scans = _noisy_scans(sd.points, sd.normals, B, cfg.scan_points or 40_000)
    s = _train_step_seconds(cfg, sd, state, poses, scans, repeats)
    rows = [row("avatar", f"{name}: train step (B={B})", f"{cfg.posmap_size}²/{cfg.num_points // 1000}k", "cpu",
                s, B, "-")]
    sd50 = _subject(body, dataclasses.replace(cfg, num_points=INFER_POINTS))
    g = torch.randn(1, cfg.c_geom, INFER_POINTS) * 0.01
    return rows + _infer_rows(name, f"{cfg.posmap_size}²/50k", state.model, sd50, g, poses, repeats)


def bench_pop(name: str, repeats: int, body) -> list[str]:
    """POP's training step and batched inference at the preset's UV sizes (the published 128² → 256²
    for ``paper``), with the same batch, losses and optimiser as fite."""
    from fite.avatar.pop import build_pop_subject

    cfg = with_method(preset(name), "pop")
    sd = build_pop_subject("bench", body, cfg)
    state = new_state(cfg, 1, seed=0)
    B = cfg.batch_size
    poses = random_pose(body.num_joints, batch=B, scale=0.5).float()
    scans = _noisy_scans(sd.points, None, B, cfg.scan_points or 40_000)
    size = f"{cfg.uv_size}²→{cfg.uv_query_size}²/{sd.uv.num_points / 1000:.1f}k"
    s = _train_step_seconds(cfg, sd, state, poses, scans, repeats)
    rows = [row("avatar", f"pop {name}: train step (B={B})", size, "cpu", s, B, "-")]
    g = state.features(torch.zeros(1, dtype=torch.long)).detach()
    return rows + _infer_rows(f"pop {name}", size, state.model, sd, g, poses, repeats)


def bench_nn(repeats: int) -> list[str]:
    g = torch.Generator().manual_seed(0)
    x = torch.rand(INFER_POINTS, 3, generator=g)
    gt = torch.rand(40_000, 3, generator=g)

    def kd():
        nearest_indices(gt, x)
        nearest_indices(x, gt)

    def cd():
        nearest_indices_cdist(gt, x)
        nearest_indices_cdist(x, gt)

    naive = time_median(cd, repeats=max(1, repeats // 2))
    fast = time_median(kd, repeats=repeats)
    return [row("avatar", "nn cdist-chunked (2 dirs)", "50k<->40k", "cpu", naive, 1, None),
            row("avatar", "nn kdtree (2 dirs)", "50k<->40k", "cpu", fast, 1, naive)]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--presets", nargs="+", default=None)
    ap.add_argument("--methods", nargs="+", choices=("fite", "pop"), default=["fite", "pop"],
                    help="fite and/or the POP baseline (default both, side by side)")
    args = ap.parse_args(argv)
    runtime.setup(num_threads=args.threads)
    repeats = 2 if args.quick else args.repeats
    presets = args.presets or (["cpu-small"] if args.quick else ["cpu-small", "paper"])
    print_header()
    body = smpl_like_body()
    for line in bench_nn(repeats):
        print(line, flush=True)
    for name in presets:
        for method in args.methods:
            for line in (bench_preset if method == "fite" else bench_pop)(name, repeats, body):
                print(line, flush=True)


if __name__ == "__main__":
    main()
