"""Picture: one avatar's predicted points meshed (screened Poisson, as the metric does) with the normal
head's normals, the template's and their bisector, beside the scan's mesh.

Usage: ``python benchmarks/normals_figure.py RUN --subject tights --split extrapolation --out PNG``
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import torch

from fite.avatar.animate import predict, spaced_frames
from fite.avatar.run import load_run
from fite.avatar.train import load_frames
from fite.data import Subject
from fite.eval import paper_metrics
from fite.geometry.poisson import PoissonSettings, closed_poisson_mesh
from fite.viz.camera import frame_views, parse_views
from fite.viz.image import contact_sheet, save_png
from fite.viz.render import render_mesh


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path)
    p.add_argument("--subject", default="tights")
    p.add_argument("--split", default="extrapolation")
    p.add_argument("--frames", type=int, default=2, help="evenly spaced frames of the split; the last is drawn")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()
    torch.set_flush_denormal(True)
    cfg, extra, model, feats, datas = load_run(a.run)
    subjects = [Subject(s) for s in extra["subjects"]]
    i = [s.name for s in subjects].index(a.subject)
    subject = subjects[i]
    fr = spaced_frames(load_frames(subject, i, dataclasses.replace(cfg, scan_points=0), split=a.split), a.frames)[-1]
    poisson = PoissonSettings(depth=8, full_depth=min(PoissonSettings.full_depth, 8))
    gt = closed_poisson_mesh((fr.points + fr.transl).numpy(), fr.normals.numpy(), poisson)
    meshes, labels = [], []
    for source in ("decoder", "template", "blend"):
        model.cfg = dataclasses.replace(cfg, output_normals=source)
        pr = predict(model, feats[i], datas[i], fr.pose[None], fr.transl[None])
        m = closed_poisson_mesh(pr.x[0].numpy(), pr.n[0].numpy(), poisson)
        chamfer = paper_metrics(*gt, *m, num_samples=50_000, rng=0).chamfer
        meshes.append(m)
        labels.append(f"{source} normals: Chamfer {1e5 * chamfer:.2f}")
    meshes.append(gt)
    labels.append(f"scan {fr.name}")
    views = parse_views("front,side")
    framing = frame_views(np.concatenate([m[0] for m in meshes]), views, 320)
    tiles = [render_mesh(v, f, view, size=320, framing=framing) for view in views for v, f in meshes]
    sheet = contact_sheet(tiles, ncols=len(meshes), labels=labels * len(views),
                          title=f"{a.run.name} {a.subject} {a.split} {fr.name}: the same points, meshed with each normal")
    save_png(a.out, sheet)
    print("wrote", a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
