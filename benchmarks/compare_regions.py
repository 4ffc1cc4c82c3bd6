"""Where two or more trained methods differ: point-to-scan error per outfit and body region.

Every run's avatar of each subject is posed in the subject's frames of one split; every predicted
point and every scan point gets the region (head, torso, arms, hands, legs, feet) of the nearest
posed body vertex's dominant joint, so the grouping is the same for every method whatever its
points are (fite's template points, POP's UV pixels, an implicit surface's samples). Per region it
prints the mean distance of predicted points to the scan (accuracy) and of scan points to the
prediction (completeness, where a method leaves the scan uncovered), in millimetres.

    python benchmarks/compare_regions.py RUN [RUN ...] [--split test] [--frames 8] [--json out.json]

Runs are ``fite train`` folders of any method (fite, POP, SNARF, SCANimate) trained on the same
subjects; the subjects' data come from the first run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from eval_unseen_motion import REGIONS, joint_regions  # noqa: E402

from fite.api import load_run  # noqa: E402
from fite.data.frame import NEEDS, read_frame  # noqa: E402
from fite.geometry.knn import KDTree  # noqa: E402


def _spaced(paths: list[Path], n: int | None) -> list[Path]:
    if not n or n >= len(paths):
        return paths
    return [paths[i] for i in np.linspace(0, len(paths) - 1, n).round().astype(int)]


def region_errors(runs: list, labels: list[str], split: str, frames: int | None) -> dict:
    """{subject: {label: {region: {"s2m": mm, "m2s": mm, "points": share of predicted points}}}}."""
    keys = list(REGIONS)
    out: dict = {}
    first = runs[0]
    for name in first.subjects:
        subj = first.subject(name)
        body = subj.body
        vertex_region = joint_regions(list(body.joint_names))[body.weights.argmax(1).cpu().numpy()]
        acc = {label: {"s2m": [[] for _ in keys], "m2s": [[] for _ in keys]} for label in labels}
        for path in _spaced(subj.frame_paths(split), frames):
            fr = read_frame(path, needs=NEEDS["avatar"], num_joints=body.num_joints)
            pose = torch.as_tensor(fr.pose, dtype=torch.float32)[None]
            transl = torch.as_tensor(fr.transl, dtype=torch.float32)[None]
            verts = body.posed_vertices(torch.as_tensor(fr.pose), torch.as_tensor(fr.transl)).cpu().numpy()
            body_tree = KDTree(verts)
            scan = np.asarray(fr.scan_pc, dtype=np.float64)
            scan_tree = KDTree(scan)
            scan_region = vertex_region[body_tree.query(scan)[1]]
            for run, label in zip(runs, labels, strict=True):
                x = run.animate(name, (pose.numpy(), transl.numpy())).points[0].astype(np.float64)
                pred_region = vertex_region[body_tree.query(x)[1]]
                s2m = scan_tree.query(x)[0]
                m2s = KDTree(x).query(scan)[0]
                for r in range(len(keys)):
                    acc[label]["s2m"][r].append(s2m[pred_region == r])
                    acc[label]["m2s"][r].append(m2s[scan_region == r])
        out[name] = {}
        for label in labels:
            rows = {}
            total = sum(len(np.concatenate(a)) for a in acc[label]["s2m"])
            for r, key in enumerate(keys):
                s = np.concatenate(acc[label]["s2m"][r])
                m = np.concatenate(acc[label]["m2s"][r])
                if len(m) == 0 and len(s) == 0:
                    continue
                rows[key] = {"s2m": 1e3 * float(s.mean()) if len(s) else float("nan"),
                             "m2s": 1e3 * float(m.mean()) if len(m) else float("nan"),
                             "points": len(s) / max(total, 1)}
            rows["all"] = {k: 1e3 * float(np.concatenate([np.concatenate(r) for r in acc[label][k]]).mean())
                           for k in ("s2m", "m2s")} | {"points": 1.0}
            out[name][label] = rows
    return out


def print_tables(errors: dict, labels: list[str]) -> None:
    """One markdown table per subject: a row per region, accuracy and completeness per method."""
    for name, per_label in errors.items():
        regions = list(per_label[labels[0]])
        print(f"\n{name}: mean distance (mm), predicted points → scan | scan points → prediction; "
              "share of predicted points")
        head = " | ".join(f"{lb} →scan | {lb} scan→ | {lb} share" for lb in labels)
        print(f"| region | {head} |")
        print("|---|" + "---:|" * (3 * len(labels)))
        for region in regions:
            cells = []
            for lb in labels:
                v = per_label[lb].get(region, {"s2m": float("nan"), "m2s": float("nan"), "points": 0.0})
                cells += [f"{v['s2m']:.2f}", f"{v['m2s']:.2f}", f"{100 * v['points']:.0f}%"]
            print(f"| {region} | " + " | ".join(cells) + " |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--frames", type=int, default=8, help="evenly spaced frames per subject (0: all)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_flush_denormal(True)
    runs = [load_run(p, device="cpu") for p in args.runs]
    labels = [r.method if r.method not in [q.method for q in runs[:i]] else f"{r.method} ({r.path.name})"
              for i, r in enumerate(runs)]
    errors = region_errors(runs, labels, args.split, args.frames or None)
    print_tables(errors, labels)
    if args.json:
        args.json.write_text(json.dumps({"split": args.split, "errors": errors}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
