"""Novel scan: fit a never-trained MakeHuman outfit from ONE scan into trained runs (fite and POP).

Synthesises the outfit on the run's body (one training scan, test frames of the same motion), then
runs the one command ``fite fit RUN --scan <that scan> --evaluate N``: fite builds the outfit's subject
folder ``RUN/fits/<outfit>`` itself (the body, the run's skinning field shared as the body is the
run's, a stage-1 template from that one scan; POP needs none), freezes the networks and fits only its
geometric features (fite: nearest-neighbour init, POP: the mean of the trained feature maps), and
measures the synthesised test frames. Its test Chamfer (paper protocol, Poisson depth 9) is compared
with the trained outfits' on the same number of test frames. Several runs (e.g. a fite run and a POP
run of the same subjects) get the same synthesised outfit and the same scan.

    python benchmarks/eval_novel_scan.py RUN [RUN2 ...] [--data DIR] [--mhclo .../female_casualsuit02.mhclo]
        [--test-frames 4] [--template-preset demo] [--init nearest]

``--mhclo`` defaults to a MakeHuman outfit of the shared data folder (``--data``, by default
``shared/data`` beside the checkout).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import add_data_argument  # noqa: E402

from fite.cli import main as fite  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", type=Path, nargs="+", help="trained runs; the outfit is synthesised once, in the first")
    add_data_argument(p)
    p.add_argument("--mhclo", type=Path, default=None,
                   help="default DATA/makehuman/clothes/female_casualsuit02/female_casualsuit02.mhclo")
    p.add_argument("--test-frames", type=int, default=4)
    p.add_argument("--template-preset", default="demo")
    p.add_argument("--init", default=None, help="fite fit --init (default: each run's own fit_init)")
    p.add_argument("--out", type=Path, default=None, help="subject folder (default RUN/novel/<outfit>)")
    a = p.parse_args()
    a.mhclo = a.mhclo or a.data / "makehuman" / "clothes" / "female_casualsuit02" / "female_casualsuit02.mhclo"
    if not a.mhclo.is_file():
        print(f"skipped: {a.mhclo} not found")
        return 0
    import yaml

    name = a.mhclo.stem
    subj = a.out or a.runs[0] / "novel" / name
    t0 = time.perf_counter()
    n = 10  # frames of the walk: frame 0 trains (the one scan), the other 9 test
    if fite([str(c) for c in ["synth", "--out", subj, "--outfit", a.mhclo, "--procedural", "walk", "--seconds", "4",
                              "--frames", n, "--split", "interpolation", "--every", n, "--poisson-depth", "8",
                              "--points", "20000", "--no-progress"]]):
        return 1
    t_synth = time.perf_counter() - t0
    methods = [yaml.safe_load((r / "config.yaml").read_text())["avatar"].get("method", "fite") for r in a.runs]
    scan = sorted((subj / "train").glob("*.npz"))[0]
    print(f"# novel scan {name}: one scan; synth {t_synth:.0f} s")
    for run, method in zip(a.runs, methods, strict=True):
        built = run / "fits" / name
        if built.is_dir():  # an earlier benchmark's outfit: build it again, so its template is timed
            shutil.rmtree(built)
        t1 = time.perf_counter()
        init = ["--init", a.init] if a.init else []
        if fite(["fit", str(run), "--scan", str(scan), "--name", name, "--template-preset", a.template_preset, *init,
                 "--evaluate", str(a.test_frames), "--no-progress"]):
            return 1
        t_fit = time.perf_counter() - t1
        fit = json.loads((built / "fit.json").read_text())
        t_tpl = fit["prepared"]["seconds"].get("template", 0.0)
        if fite(["evaluate", str(run), "--split", "test", "--frames", str(a.test_frames), "--poisson-depth", "9",
                 "--out", str(run / "novel" / "trained_eval"), "--no-progress"]):
            return 1
        ev = json.loads((run / "novel" / "trained_eval" / "metrics_test.json").read_text())
        trained_ch = {k: v["mean_chamfer_x1e5"] for k, v in ev["subjects"].items()}
        novel = fit["test"]["mean_chamfer"] * 1e5
        worst = max(trained_ch.values())
        mean = sum(trained_ch.values()) / len(trained_ch)
        print(f"# {method} ({run}): one command {t_fit:.0f} s (template {t_tpl:.0f} s, fit {fit['seconds']:.0f} s: "
              f"{fit['iterations']} iterations, {fit['init']} init; skinning {fit['prepared']['skinning']}), "
              f"{args_frames(fit)} test frames")
        print(f"# {method} novel test Chamfer x1e5 {novel:.3f} (base {fit['test']['mean_chamfer_base'] * 1e5:.3f}); "
              "trained " + ", ".join(f"{k} {v:.3f}" for k, v in trained_ch.items())
              + f"; ratio to their mean {novel / mean:.2f}, to the worst {novel / worst:.2f} (goal <= 2)")
    return 0


def args_frames(fit: dict) -> int:
    return len(fit["test"]["frames"])


if __name__ == "__main__":
    sys.exit(main())
