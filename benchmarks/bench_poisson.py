"""The scanner's Poisson closure: seconds per frame with 1 or 2 worker processes × 1 or 2 OpenMP threads.

The demo's synth closes every frame by a depth-8 screened Poisson in ``--workers`` processes. This
benchmark scans the demo's three outfits at evenly spaced frames of the walk (the raw, merged scanner
points that ``fite synth`` hands to Poisson), then closes the same point sets in every configuration
and reports wall seconds per frame (the throughput a user sees) and CPU seconds per frame. Wall time
per frame is total wall time / frames, so 2 workers that each take 10 s per frame give 5 s.

    python benchmarks/bench_poisson.py [--frames 4] [--depth 8]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import print_header, row  # noqa: E402

OUTFITS = ("tights", "skirt", "long-dress")


def raw_points(outfit: str, frames: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """The scanner's oriented points of ``frames`` evenly spaced walk frames of ``outfit`` (demo settings)."""
    from fite.synth.deform import pose_body_visible, pose_outfit
    from fite.synth.generate import _scene, pick_frames, resolve_motion
    from fite.synth.scanner import ScannerSettings, scan_visible_surface

    build, out = _scene(json.dumps({}), outfit)
    body = build.body
    seq = resolve_motion("walk", body, fps=30.0, seconds=4.0)
    settings = ScannerSettings(num_views=32, pixel_m=0.004)
    pts = []
    for i in pick_frames(seq.num_frames, frames):
        pose = seq.poses[i].detach().cpu().numpy().astype(np.float64)
        transl = seq.transl[i].detach().cpu().numpy().astype(np.float64)
        garments = pose_outfit(out, body, pose, transl)
        visible = pose_body_visible(out, body, pose, transl)
        skin = (visible[0], body.faces.detach().cpu().numpy().astype(np.int64))
        pts.append(scan_visible_surface([skin] + garments, settings, np.random.default_rng([seed, i])))
    return pts


def _close(args) -> tuple[float, float]:
    """One closure as fite synth does it (cube growing included) → (wall s, CPU s of this process)."""
    p, n, depth, threads = args
    import dataclasses

    from fite.synth.scanner import ScannerSettings, _closed_poisson

    s = dataclasses.replace(ScannerSettings().poisson, depth=depth, num_threads=threads)
    t0, c0 = time.perf_counter(), time.process_time()
    _closed_poisson(p, n, s)
    return time.perf_counter() - t0, time.process_time() - c0


def run_config(point_sets, depth: int, workers: int, threads: int) -> tuple[float, float, float]:
    """→ (wall s per frame, mean s per closure inside a worker, CPU s per frame)."""
    jobs = [(p, n, depth, threads) for p, n in point_sets]
    t0 = time.perf_counter()
    if workers == 1:
        res = [_close(j) for j in jobs]
    else:
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            list(pool.map(_close, jobs[:workers]))  # warm: import pymeshlab in every worker
            t0 = time.perf_counter()
            res = list(pool.map(_close, jobs))
    wall = time.perf_counter() - t0
    return wall / len(jobs), float(np.mean([r[0] for r in res])), float(np.mean([r[1] for r in res]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=4, help="walk frames per outfit (default 4)")
    ap.add_argument("--depth", type=int, default=8, help="Poisson depth (default 8, the demo's)")
    args = ap.parse_args()
    print_header()
    t0 = time.perf_counter()
    sets = [ps for o in OUTFITS for ps in raw_points(o, args.frames)]
    print(f"# {len(sets)} frames ({', '.join(OUTFITS)}), {np.mean([len(p) for p, _ in sets]):.0f} points "
          f"each on average, scanned in {time.perf_counter() - t0:.0f} s; {os.cpu_count()} cores")
    _close((*sets[0], args.depth, 1))  # warm this process
    base = None
    for workers in (1, 2):
        for threads in (1, 2):
            per_frame, inside, cpu = run_config(sets, args.depth, workers, threads)
            base = base or per_frame
            print(row("poisson", f"{workers} worker(s) x {threads} thr", f"{len(sets)} fr d{args.depth}", "cpu",
                      per_frame, 1, base))
            print(f"#   {workers} worker(s) x {threads} OpenMP thread(s): {per_frame:.2f} s per frame (wall), "
                  f"{inside:.2f} s per closure inside a worker, {cpu:.2f} CPU-s per closure")


if __name__ == "__main__":
    main()
