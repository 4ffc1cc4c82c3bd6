"""Synthetic scans (`fite synth`): the embedded outfits on a CMU BVH, time split per stage, quality.

One generation per outfit (a run takes minutes, so no repeats: each row's median_ms is the mean time
per frame of that stage over the run's frames, summed over the 2 workers' CPU; ``wall`` is the whole
run). Prints the scan quality (penetration, scan points inside the body, leg gap) and copies
each preview sheet to ``--img-dir`` (docs/img by default). ``--bvh`` and ``--mhclo`` default to files
of the shared data folder (``--data``, by default ``shared/data`` beside the checkout).

    python benchmarks/bench_synth.py [--frames 60] [--depth 8] [--outfits tights skirt long-dress]
        [--data DIR] [--bvh DIR/mocap/cmu_131_01.bvh] [--mhclo .../female_elegantsuit01.mhclo]
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import ROOT, add_data_argument, print_header, row  # noqa: E402

from fite import runtime  # noqa: E402
from fite.data.check import check_subject  # noqa: E402
from fite.synth.generate import STAGES, generate_subject  # noqa: E402
from fite.synth.scanner import ScannerSettings  # noqa: E402


def _cpu_s() -> float:
    """CPU seconds of this process and of its finished children (the worker pools)."""
    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                  resource.getrusage(resource.RUSAGE_CHILDREN)))


def _run(name: str, outfit: str, motion, frames: int, depth: int, out: Path, img: Path | None,
         workers: int, **kw) -> None:
    scanner = ScannerSettings(poisson=dataclasses.replace(ScannerSettings().poisson, depth=depth))
    t0, c0 = time.perf_counter(), _cpu_s()
    rep = generate_subject(out / name, outfit_spec=outfit, motion=motion, frames=frames, scanner=scanner,
                           workers=workers, fresh=True, progress=False, **kw)
    wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
    n = max(1, sum(rep.written.values()))
    size = f"{n} frames d{depth}"
    for stage in STAGES:
        print(row("synth", f"{name} {stage}", size, "cpu", rep.timings[stage] / n, 1, "-"))
    print(row("synth", f"{name} wall", size, "cpu", wall, n, "-"))
    print(row("synth", f"{name} cpu total", size, "cpu", cpu, n, "-"))
    print(f"# {name}: {cpu:.0f} CPU-s in {wall:.0f} s wall: {cpu / wall:.2f} cores busy on average "
          f"(2 idle cores: ~{cpu / 2:.0f} s)")
    for line in rep.summary_lines()[2:]:
        print(f"# {name}: {line}")
    report = check_subject(out / name)
    print(f"# {name}: check_subject ok={report.ok} closed={report.closed_meshes}")
    if img is not None:
        img.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(out / name / "preview.png", img / f"synth_{name}.png")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--depth", type=int, default=8)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--outfits", nargs="*", default=["tights", "skirt", "long-dress"])
    add_data_argument(p)
    p.add_argument("--bvh", type=Path, default=None, help="default DATA/mocap/cmu_131_01.bvh")
    p.add_argument("--mhclo", type=Path, default=None,
                   help="default DATA/makehuman/clothes/female_elegantsuit01/female_elegantsuit01.mhclo")
    p.add_argument("--mhclo-frames", type=int, default=12)
    p.add_argument("--out", type=Path, default=Path("/tmp/bench_synth"))
    p.add_argument("--img-dir", type=Path, default=ROOT / "docs" / "img")
    a = p.parse_args()
    a.bvh = a.bvh or a.data / "mocap" / "cmu_131_01.bvh"
    a.mhclo = a.mhclo or a.data / "makehuman" / "clothes" / "female_elegantsuit01" / "female_elegantsuit01.mhclo"
    runtime.setup(num_threads=1)
    print_header()
    if a.mhclo_frames and a.mhclo.is_file():
        _run("elegantsuit01_walk", str(a.mhclo), "walk", a.mhclo_frames, a.depth, a.out, a.img_dir,
             a.workers, seconds=2.0)
    t0, c0 = time.perf_counter(), _cpu_s()
    for outfit in a.outfits:
        _run(outfit, outfit, str(a.bvh), a.frames, a.depth, a.out, a.img_dir, a.workers)
    print(f"# {len(a.outfits)} outfits x {a.frames} frames: {time.perf_counter() - t0:.1f} s wall, "
          f"{_cpu_s() - c0:.0f} CPU-s")


if __name__ == "__main__":
    main()
