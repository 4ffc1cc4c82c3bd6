"""SNARF baseline benchmark: its training step and its posed surface per frame, beside fite's stage-1 step.

Usage: ``python benchmarks/bench_snarf.py [data/<subject>] [--preset cpu-small] [--threads N] [--repeats 3]``
(default subject: the synthetic SMPL-like body posed at random, its scans the posed body).

- ``snarf train step``: one SNARF step (fresh samples, labels, multi-start Broyden through the learned
  skinning with the implicit gradient, occupancy, bootstrap off) at the preset's batch and points;
- ``fite template step (pool)``: fite's stage-1 step at the same batch and points, from its pruned
  correspondence pool (the naive case of the ratio is SNARF's step);
- ``snarf posed surface``: one pose's posed surface (posed-grid root finding at ``posed_resolution``,
  marching cubes, ``output_points`` samples), what ``fite evaluate`` pays per frame.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_header, row, time_median  # noqa: E402

from fite import runtime  # noqa: E402


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("subject", nargs="?", type=Path, help="subject folder with closed training scans")
    ap.add_argument("--preset", default="cpu-small", help="SNARF preset (default cpu-small)")
    ap.add_argument("--threads", type=int, help="torch threads")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    runtime.setup(num_threads=args.threads)

    from fite.data import NEEDS, Subject
    from fite.template.snarf import SnarfTraining, snarf_train_frames
    from fite.template.snarf_run import PRESETS, SnarfAvatar, SnarfSubject, canonical_cube
    from fite.testing import smpl_like_body, write_template_subject

    cfg = PRESETS[args.preset]()
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.subject or write_template_subject(Path(tmp) / "s", smpl_like_body(), frames=6, resolution=48)
        subject = Subject(folder)
        scans = list(subject.iter_frames("train", needs=NEEDS["template"]))
        body, settings, tcfg = subject.body, cfg.settings(), cfg.template_config()
        tf, _ = snarf_train_frames(body, scans, settings)
        centre, side = canonical_cube(body, settings.leg_angle_deg)
        run = SnarfTraining.start(body, tf, tcfg, dataclasses.replace(settings, bootstrap_steps=1), centre=centre,
                                  side=side, generator=torch.Generator().manual_seed(0))
        run.step = 1  # past the bootstrap: the steady step
        print_header()
        pts = cfg.batch_size * (cfg.points_per_frame + cfg.global_points_per_frame)
        size = f"{cfg.batch_size}x{cfg.points_per_frame + cfg.global_points_per_frame} pts"
        snarf_s = time_median(run.step_once, repeats=args.repeats)
        print(row("snarf", f"{args.preset}: train step", size, "cpu", snarf_s, pts, None))
        print(row("template", f"{args.preset}: fite step (pool)", size, "cpu",
                  _fite_pool_step(subject, cfg, args.repeats), pts, snarf_s))
        avatar = SnarfAvatar(cfg, {subject.name: run})
        sd = SnarfSubject.of(subject.name, body, cfg.output_points)
        pose = torch.as_tensor(scans[0].pose, dtype=torch.float32).reshape(1, -1, 3)
        t0 = time.perf_counter()
        try:
            avatar.predict_poses(sd, pose, torch.zeros(1, 3))
            print(row("snarf", f"{args.preset}: posed surface", f"{cfg.posed_resolution}^3 -> "
                      f"{cfg.output_points // 1000}k", "cpu", time.perf_counter() - t0, 1, "-"))
        except Exception as e:  # an untrained network may have no posed surface: say so
            print(f"# snarf posed surface: {type(e).__name__}: {e}")


def _fite_pool_step(subject, cfg, repeats: int) -> float:
    """fite's stage-1 step (pruned pool) with SNARF's batch, points and network widths."""
    from fite.data import NEEDS
    from fite.skinning import load_skinning_field
    from fite.template import pool as pl
    from fite.template import train as tr
    from fite.template.build import prepare_frames
    from fite.template.config import cpu_small
    from fite.template.correspondence import FieldSampler, init_joint_indices
    from fite.template.network import OccupancyNetwork, pose_condition

    tcfg = dataclasses.replace(cpu_small(), width=cfg.width, depth=cfg.depth, skip_layer=cfg.skip_layer,
                               batch_size=cfg.batch_size, points_per_frame=cfg.points_per_frame,
                               global_points_per_frame=cfg.global_points_per_frame, train_precision="float32",
                               pool_points=5000)
    body = subject.body
    field = load_skinning_field(subject.skinning_path, body=body)
    tf = prepare_frames(body, field, list(subject.iter_frames("train", needs=NEEDS["template"])), tcfg)
    sampler, idx = FieldSampler(field), init_joint_indices(body.joint_names, tcfg.init_joints)
    pools = pl.build_pool(tf, sampler, idx, None, tcfg, seed=1)
    model = OccupancyNetwork(body.num_joints, tcfg, centre=field.centre.float(), side=field.side)
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr)
    cond = pose_condition(torch.stack([f.pose for f in tf])).float()
    items = [k % len(tf) for k in range(tcfg.batch_size)]
    g = torch.Generator().manual_seed(0)

    def step():
        loss, _ = tr.step_loss(model.flat, pl.draw_batch(pools, items, tcfg, g), cond[items], None, None, tcfg)
        opt.zero_grad()
        loss.backward()
        opt.step()

    return time_median(step, repeats=repeats)


if __name__ == "__main__":
    main()
