"""Stage 1 benchmark: a training step with the correspondence pool vs Broyden every step, pool build,
and the compiled vs torch Broyden. Usage: ``python benchmarks/bench_template.py [data/<subject>] [--threads N]``
(default: a posed smpl-like body as the scans, a 48³ field; torch's thread count unless given).
Each step case runs unpruned (the MLP on every start, with its mask) and pruned (only the valid,
de-duplicated candidates); the per-step case solves all frames of the step in one batched Broyden
call. Like for like (same pruning) the ratio is (sampling + labelling + Broyden + MLP) / MLP; the
pruned pool is also set against the published, unpruned per-step step. The per-step case runs
once with each Broyden backend (the compiled kernel, and the batched torch code as the published
implementation has it); the pool's step does not depend on it. The MLP runs in the preset's
training precision, as ``fite template`` runs it."""

from __future__ import annotations

import dataclasses
import sys
import time

import torch
from _common import HEADER, row, time_median

from fite import runtime
from fite.template import build as bd
from fite.template import pool as pl
from fite.template import train as tr
from fite.template.config import preset
from fite.template.correspondence import FieldSampler, find_correspondences, init_joint_indices
from fite.template.hands import hand_regions
from fite.template.network import OccupancyNetwork, pose_condition, resolve_precision


def _inputs(path: str | None):
    from fite.data import NEEDS, ScanFrame, Subject
    from fite.skinning import SkinningConfig, load_skinning_field, solve_skinning_field
    from fite.testing import random_pose, smpl_like_body

    if path:
        s = Subject(path)
        return s.body, load_skinning_field(s.artefact_dir / "skinning.npz", body=s.body), \
            list(s.iter_frames("train", needs=NEEDS["template"]))
    body = smpl_like_body()
    field = solve_skinning_field(body, SkinningConfig(resolution=48)).field
    frames = []
    for k in range(4):
        pose = random_pose(24, scale=0.4, rng=__import__("numpy").random.default_rng(k)).numpy()
        frames.append(ScanFrame(pose=pose, transl=pose[0] * 0, scan_v=body.posed_vertices(
            torch.from_numpy(pose)).numpy(), scan_f=body.faces.numpy(), name=str(k)))
    return body, field, frames


def main() -> None:
    argv = sys.argv[1:]
    threads = None
    if "--threads" in argv:
        k = argv.index("--threads")
        threads = int(argv[k + 1])
        del argv[k : k + 2]
    runtime.setup(num_threads=threads)
    body, field, frames = _inputs(argv[0] if argv else None)
    cfg = preset("cpu-small")
    print(f"torch threads {torch.get_num_threads()}; preset cpu-small; {len(frames)} frames")
    print(HEADER)
    tf = bd.prepare_frames(body, field, frames, cfg)
    sampler = FieldSampler(field)
    idx = init_joint_indices(body.joint_names, cfg.init_joints)
    cp = field.canonical_pose.double()
    hands = hand_regions(body, cp, cfg)
    cond = pose_condition(torch.stack([f.pose for f in tf])).float()
    model = OccupancyNetwork(body.num_joints, cfg, centre=field.centre.float(), side=field.side)
    precision = resolve_precision(cfg.train_precision)
    model.hidden_bf16 = precision == "bfloat16"
    print(f"training precision {precision}")
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    g = torch.Generator().manual_seed(0)
    n_pts = (cfg.points_per_frame + cfg.global_points_per_frame) * cfg.batch_size
    x = torch.rand(20000, 3) - 0.5
    B = tf[0].B[None]
    t_t = time_median(lambda: find_correspondences(sampler, x[None], B, idx, backend="torch"),
                      repeats=3)
    t_n = time_median(lambda: find_correspondences(sampler, x[None], B, idx, backend="numba"),
                      repeats=3)
    print(row("template", "broyden torch", f"{20000 * len(idx)} starts", "cpu", t_t,
              20000 * len(idx), None))
    print(row("template", "broyden numba", f"{20000 * len(idx)} starts", "cpu", t_n,
              20000 * len(idx), t_t))
    pools = {}
    for prune in (False, True):
        c = dataclasses.replace(cfg, prune=prune)
        t0 = time.perf_counter()
        pools[prune] = pl.build_pool(tf, sampler, idx, hands, c, seed=1)
        print(row("template", f"pool build prune={prune}", f"{len(tf)}x{cfg.pool_points} pts",
                  "cpu", time.perf_counter() - t0, len(tf) * cfg.pool_points, "-"))

    def step(make):
        batch = make()
        loss, _ = tr.step_loss(model.flat, batch, cond[: cfg.batch_size], None, None, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()

    items = list(range(min(cfg.batch_size, len(tf))))
    t_naive = {}
    for prune in (False, True):
        for backend in ("numba", "torch"):
            c = dataclasses.replace(cfg, broyden_backend=backend)
            t_naive[prune, backend] = time_median(lambda c=c, prune=prune: step(
                lambda: pl.per_step_batch(tf, items, sampler, idx, hands, c, g, prune=prune)),
                repeats=5)
            print(row("template", f"step per-step{'+prune' * prune} {backend}", f"{n_pts} pts",
                      "cpu", t_naive[prune, backend], n_pts, None))
    for prune in (False, True):
        c = dataclasses.replace(cfg, prune=prune)
        t = time_median(lambda c=c, prune=prune: step(lambda: pl.draw_batch(pools[prune], items,
                                                                            c, g)), repeats=5)
        # like for like (the same candidate handling in both), and against the published per-step
        for against in ((True, False) if prune else (False,)):
            for backend in ("numba", "torch"):
                print(row("template", f"step pool{'+prune' * prune} vs per-step{'+prune' * against}"
                          f" {backend}", f"{n_pts} pts", "cpu", t, n_pts, t_naive[against, backend]))


if __name__ == "__main__":
    main()
