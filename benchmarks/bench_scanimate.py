"""SCANimate baseline benchmark: its step per training phase and its posed surface per frame, beside SNARF's.

Usage: ``python benchmarks/bench_scanimate.py [data/<subject>] [--preset cpu-small] [--threads N] [--repeats 3]``
(default subject: the synthetic SMPL-like body posed at random, its scans the posed body).

- ``scanimate skinning / cycle / sdf step``: one step of each phase at the preset's batch and points
  (the SDF step differentiates the SDF's spatial gradient: the Eikonal and normal terms);
- ``snarf train step``: SNARF's step at the same preset (the peer of the ratio: both learn their
  skinning; SNARF pays a multi-start Broyden search per point, SCANimate one inverse-skinning pass);
- ``scanimate posed surface``: one pose's surface (canonical marching cubes at ``resolution``, forward
  skinning of the vertices, ``output_points`` samples) beside SNARF's posed-grid root finding, what
  ``fite evaluate`` pays per frame.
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
    ap.add_argument("--preset", default="cpu-small", help="SCANimate and SNARF preset (default cpu-small)")
    ap.add_argument("--threads", type=int, help="torch threads")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    runtime.setup(num_threads=args.threads)

    from fite.data import NEEDS, Subject
    from fite.template import scanimate_run as sr
    from fite.template import snarf_run as nr
    from fite.template.scanimate import scanimate_frames
    from fite.template.snarf import SnarfTraining, snarf_train_frames
    from fite.testing import smpl_like_body, write_template_subject

    cfg = sr.PRESETS[args.preset]()
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.subject or write_template_subject(Path(tmp) / "s", smpl_like_body(), frames=6, resolution=48)
        subject = Subject(folder)
        scans = list(subject.iter_frames("train", needs=NEEDS["template"]))
        body = subject.body
        t0 = time.perf_counter()
        frames = scanimate_frames(body, scans, body.canonical_pose(cfg.leg_angle_deg).double(),
                                  samples=cfg.scan_samples)
        prep = time.perf_counter() - t0
        run = sr._start(body, frames, cfg, seed=0)
        print_header()
        print(row("scanimate", f"{args.preset}: prepare frames", f"{len(frames)} scans", "cpu", prep, len(frames), "-"))
        a, b, _ = run.phase_steps
        size = f"{cfg.batch_size}x{cfg.scan_points} pts"
        times = {}
        for phase, at in (("skinning", 0), ("cycle", a), ("sdf", a + b)):
            run.step = at

            def once(at=at):
                run.step = at
                run.step_once()

            times[phase] = time_median(once, repeats=args.repeats)
        snarf_cfg = nr.PRESETS[args.preset]()
        settings = dataclasses.replace(snarf_cfg.settings(), bootstrap_steps=1)
        tf, _ = snarf_train_frames(body, scans, settings)
        centre, side = nr.canonical_cube(body, settings.leg_angle_deg)
        snarf = SnarfTraining.start(body, tf, snarf_cfg.template_config(), settings, centre=centre, side=side,
                                    generator=torch.Generator().manual_seed(0))
        snarf.step = 1
        snarf_s = time_median(snarf.step_once, repeats=args.repeats)
        spts = snarf_cfg.batch_size * (snarf_cfg.points_per_frame + snarf_cfg.global_points_per_frame)
        print(row("snarf", f"{args.preset}: train step", f"{snarf_cfg.batch_size}x"
                  f"{snarf_cfg.points_per_frame + snarf_cfg.global_points_per_frame} pts", "cpu", snarf_s, spts, None))
        for phase, s in times.items():
            print(row("scanimate", f"{args.preset}: {phase} step", size, "cpu", s, cfg.batch_size * cfg.scan_points,
                      snarf_s))
        steps = run.phase_steps
        total = sum(n * times[p] for n, p in zip(steps, ("skinning", "cycle", "sdf"), strict=True))
        print(f"# {args.preset} on {len(frames)} frames: phases {steps[0]} + {steps[1]} + {steps[2]} steps, "
              f"projected {total / 60:.1f} min per outfit")
        pose = torch.as_tensor(scans[0].pose, dtype=torch.float32).reshape(1, -1, 3)
        sd = nr.SnarfSubject.of(subject.name, body, cfg.output_points)
        run.model.eval()
        t0 = time.perf_counter()
        try:
            sr.ScanimateAvatar(cfg, {subject.name: run}).predict_poses(sd, pose, torch.zeros(1, 3))
            sc_s = time.perf_counter() - t0
        except Exception as e:  # an untrained network may have no surface: say so
            print(f"# scanimate posed surface: {type(e).__name__}: {e}")
            sc_s = None
        t0 = time.perf_counter()
        try:
            nr.SnarfAvatar(snarf_cfg, {subject.name: snarf}).predict_poses(sd, pose, torch.zeros(1, 3))
            sn_s = time.perf_counter() - t0
            print(row("snarf", f"{args.preset}: posed surface", f"{snarf_cfg.posed_resolution}^3", "cpu", sn_s, 1, None))
        except Exception as e:
            print(f"# snarf posed surface: {type(e).__name__}: {e}")
            sn_s = None
        if sc_s is not None:
            print(row("scanimate", f"{args.preset}: posed surface", f"{cfg.resolution}^3 -> "
                      f"{cfg.output_points // 1000}k", "cpu", sc_s, 1, sn_s or "-"))


if __name__ == "__main__":
    main()
