"""Run every stage benchmark and print one table: throughput, ratio to the naive baseline, peak memory.

Each ``bench_*.py`` runs in its own process (so peak RSS is per stage, measured by the kernel through
``os.wait4``); its rows are gathered into one table with a ``peak_rss_gb`` column, then the
per-script tables follow. ``--quick`` passes each script its small settings (minutes in all).

    python benchmarks/run_all.py [--quick] [--only skinning template ...] [--markdown out.md]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).parent
QUICK_ARGS = {
    "synth": ["--frames", "6", "--outfits", "tights", "skirt", "--mhclo-frames", "0", "--img-dir", "/tmp/fite_bench_img"],
    "skinning": ["--quick"],
    "posmap": ["--quick"],
    "avatar": ["--quick"],
}


def _run(script: Path, args: list[str]) -> tuple[str, float, float, int]:
    proc = subprocess.Popen([sys.executable, str(script), *args], stdout=subprocess.PIPE, text=True)
    t0 = time.perf_counter()
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    return out, time.perf_counter() - t0, usage.ru_maxrss / 1024**2, os.waitstatus_to_exitcode(status)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _rows(text: str) -> list[list[str]]:
    """Table lines of a script (``_common.row``: stage, case and size (both may hold spaces), device,
    ms, items/s, ratio and any trailing facts); other lines are skipped."""
    rows = []
    for line in text.splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split()
        dev = [k for k in range(1, len(parts) - 2) if parts[k].split(":")[0] in ("cpu", "cuda", "mps")
               and _is_number(parts[k + 1]) and _is_number(parts[k + 2])]
        if not dev:
            continue
        k = dev[-1]
        rows.append([parts[0], " ".join(parts[1:k]), parts[k], parts[k + 1], parts[k + 2],
                     " ".join(parts[k + 3:]) or "-"])
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="each script's small settings")
    p.add_argument("--only", nargs="*", help="stage names (bench_<name>.py)")
    p.add_argument("--markdown", type=Path, help="also write the combined table as markdown here")
    a = p.parse_args()
    scripts = sorted(HERE.glob("bench_*.py"))
    if a.only:
        scripts = [s for s in scripts if s.stem.removeprefix("bench_") in a.only]
    table, sections = [], []
    for script in scripts:
        name = script.stem.removeprefix("bench_")
        print(f"# running {script.name} …", file=sys.stderr, flush=True)
        out, secs, rss, rc = _run(script, QUICK_ARGS.get(name, []) if a.quick else [])
        sections.append(f"\n## {script.name} ({secs:.0f} s, peak RSS {rss:.2f} GB, exit {rc})\n{out}")
        table += [r + [f"{rss:.2f}"] for r in _rows(out)]
    head = ["stage", "case / size", "device", "median_ms", "items_per_s", "ratio_vs_naive", "peak_rss_gb"]
    widths = [max(len(str(r[i])) for r in [head, *table]) for i in range(len(head))]
    print(" ".join(h.ljust(w) for h, w in zip(head, widths, strict=True)))
    for r in table:
        print(" ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)))
    for s in sections:
        print(s)
    if a.markdown:
        md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        md += ["| " + " | ".join(r) + " |" for r in table]
        a.markdown.write_text("\n".join(md) + "\n")


if __name__ == "__main__":
    main()
