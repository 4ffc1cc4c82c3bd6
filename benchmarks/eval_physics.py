"""Simulated against procedural garments: cost, contact, stretch, the hem's swing, pictures.

Reads subject folders made by ``fite synth --physics`` and, for each, its procedural twin (the same
``fite synth`` command without ``--physics``). For every simulated motion frame (the cache
``fite/physics/motion.npz`` holds all of them) it measures the garments' signed distance to the posed
body and the stretch of the free cloth's edges; it plots the hem's offset from the pelvis along the
walking direction and its height, simulated and procedural, over the motion with the pelvis speed
(``physics_hem_<name>.png``), and draws simulated vs procedural frames side by side
(``physics_sheet_<name>.png``). One JSON line per subject goes to stdout.

    python benchmarks/eval_physics.py PHYS_SUBJECT:PROC_SUBJECT [...] [--img-dir docs/img] [--every 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import igl
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import ROOT  # noqa: E402

from fite import runtime  # noqa: E402
from fite._util.io import load_npz  # noqa: E402
from fite.data.subject import Subject  # noqa: E402

HEM_BAND_M = 0.02  # hem: rest vertices within this of the garment's lowest rest vertex


def _scene(subject: Subject):
    from fite.body.anny import build_anny
    from fite.synth.garments import make_outfit

    settings = subject.info["settings"]
    build = build_anny(**settings["phenotype"])
    return build, make_outfit(settings["outfit"], build)


def _motion(subject: Subject, body):
    from fite.motion.resolve import resolve_motion

    m = subject.info["settings"]["motion"]
    return resolve_motion(m["name"] if Path(m["name"]).is_file() else _find_motion(m["name"]), body,
                          fps=m["fps"])


def _find_motion(name: str) -> str:
    for base in (ROOT.parent / "shared" / "data" / "mocap", Path("/work/shared/data/mocap")):
        p = base / f"{Path(name).stem}.bvh"
        if p.is_file():
            return str(p)
    return name


def _hem_track(v: np.ndarray, hem: np.ndarray, pelvis: np.ndarray, forward: np.ndarray) -> tuple:
    """(frames,) forward offset and height of the hem centroid relative to the pelvis joint."""
    c = v[:, hem].mean(1) - pelvis
    return c[:, [0, 2]] @ forward, c[:, 1]


def evaluate(phys_dir: Path, proc_dir: Path, img_dir: Path, every: int) -> dict:
    from fite.geometry.mesh import mesh_edges
    from fite.synth.deform import DeformOptions, frame_context, pose_outfit
    from fite.synth.physics import PhysicsSettings, edge_stretch, free_vertices
    from fite.viz import View, contact_sheet, render_mesh, save_png
    from fite.viz.camera import Framing

    phys = Subject(phys_dir)
    build, outfit = _scene(phys)
    body = build.body
    seq = _motion(phys, body)
    z = load_npz(phys_dir / "fite" / "physics" / "motion.npz")
    frames = z["frames"].astype(np.int64)
    sim = {i: z[f"garment{i}_v"].astype(np.float64) for i in range(len(outfit.garments)) if f"garment{i}_v" in z}
    rec = phys.info["settings"]["physics"]
    settings = PhysicsSettings(**{k: rec[k] for k in (f.name for f in dataclasses.fields(PhysicsSettings))})
    free = free_vertices(outfit, settings)
    stats = phys.info.get("physics_stats", {})
    bf = body.faces.numpy().astype(np.int64)
    sign = igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER
    pelvis_id = body.joint_index("pelvis")
    sds, pelvis = [], []
    for j, f in enumerate(frames):
        ctx = frame_context(body, seq.poses[f].numpy(), seq.transl[f].numpy(), DeformOptions())
        gv = np.concatenate([sim[i][j] for i in sim])
        sds.append(igl.signed_distance(gv, ctx.body_v, bf, sign)[0])
        pelvis.append(ctx.A[pelvis_id, :3, 3] + ctx.A[pelvis_id, :3, :3] @ body.joints[pelvis_id].numpy())
    sd = np.concatenate(sds)
    pelvis = np.asarray(pelvis)
    stretch = np.concatenate([edge_stretch(sim[i], outfit.garments[i].vertices,
                                           (e := mesh_edges(outfit.garments[i].faces))[free[i][e].all(1)]).ravel()
                              for i in sim])
    travel = pelvis[-1, [0, 2]] - pelvis[0, [0, 2]]
    forward = travel / max(np.linalg.norm(travel), 1e-9)
    g_id = max(sim, key=lambda i: int(free[i].sum()))  # the garment with the most free cloth
    g = outfit.garments[g_id]
    hem = np.flatnonzero(g.vertices[:, 1] <= g.vertices[:, 1].min() + HEM_BAND_M)
    hem_fwd, hem_h = _hem_track(sim[g_id], hem, pelvis, forward)
    picked = frames[::every]
    proc_v = np.stack([pose_outfit(dataclasses.replace(outfit, garments=(g,)), body, seq.poses[f].numpy(),
                                   seq.transl[f].numpy())[0][0] for f in picked])
    p_fwd, p_h = _hem_track(proc_v, hem, pelvis[::every], forward)
    speed = np.linalg.norm(np.diff(pelvis[:, [0, 2]], axis=0), axis=1) * seq.fps
    stop = _stop_frame(speed)
    lag = {"after_stop_hem_forward_range_mm_phys": float(1e3 * np.ptp(hem_fwd[stop:])) if stop is not None else None,
           "after_stop_hem_forward_range_mm_proc": (float(1e3 * np.ptp(p_fwd[picked >= stop]))
                                                    if stop is not None and (picked >= stop).sum() > 1 else None)}
    name = phys_dir.name
    _plot_hem(img_dir / f"physics_hem_{name}.png", frames / seq.fps, hem_fwd, hem_h, picked / seq.fps, p_fwd, p_h,
              np.arange(1, len(frames)) / seq.fps, speed, None if stop is None else stop / seq.fps, name)
    # contact sheet: simulated vs procedural (vs the procedural twin's scan)
    proc = Subject(proc_dir)
    sheet_frames = [int(x) for x in np.linspace(0, len(frames) - 1, 4).round()]
    images, labels = [], []
    for f in sheet_frames:
        posed = pose_outfit(outfit, body, seq.poses[f].numpy(), seq.transl[f].numpy())
        ctx = frame_context(body, seq.poses[f].numpy(), seq.transl[f].numpy(), DeformOptions())
        for label, garments in (("physics", [(sim[i][f] if i in sim else posed[i][0], gg.faces)
                                             for i, gg in enumerate(outfit.garments)]),
                                ("procedural", posed)):
            v = np.concatenate([ctx.body_v] + [x for x, _ in garments])
            offs = np.cumsum([0, len(ctx.body_v)] + [len(x) for x, _ in garments])
            faces = np.concatenate([bf] + [ff + offs[k + 1] for k, (_, ff) in enumerate(garments)])
            col = np.concatenate([np.tile([0.85, 0.72, 0.62], (len(ctx.body_v), 1))]
                                 + [np.tile([0.35, 0.45, 0.75], (len(x), 1)) for x, _ in garments])
            for view in (View.named("front"), View.named("side")):
                framing = Framing(0.5 * (v.min(0) + v.max(0)), 0.9 * 260 / float(np.ptp(v[:, 1])))
                images.append(render_mesh(v, faces, view, size=260, colors=col, framing=framing, supersample=2))
                labels.append(f"{label} f{f} {view.name}")
    save_png(img_dir / f"physics_sheet_{name}.png",
             contact_sheet(images, 4, labels, title=f"{name}: simulated vs procedural ({proc.root.name})"))
    return {"subject": name, "outfit": phys.info["settings"]["outfit"], "frames": int(len(frames)),
            "motion_stats": stats.get("motion"), "canonical_stats": stats.get("canonical"),
            "nan": int((~np.isfinite(sd)).sum()),
            "vertex_frames": int(sd.size), "frac_sd_ge_minus_1mm": float((sd >= -1e-3).mean()),
            "frac_sd_ge_plus_1mm": float((sd >= 1e-3).mean()), "min_sd_mm": float(1e3 * sd.min()),
            "edge_stretch_p99": float(np.percentile(stretch, 99)), "edge_stretch_p50": float(np.median(stretch)),
            "stop_frame": stop, **lag}


def _stop_frame(speed: np.ndarray, threshold: float = 0.1) -> int | None:
    """The first frame from which the pelvis stays slower than ``threshold`` m/s (the walker stopped)."""
    slow = speed < threshold
    for k in range(len(slow)):
        if slow[k:].all() and k < len(slow) - 5:
            return k + 1
    return None


def _plot_hem(path: Path, t, fwd, h, tp, pf, ph, ts, speed, stop, name) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    ax[0].plot(t, 1e3 * fwd, label="simulated")
    ax[0].plot(tp, 1e3 * pf, "o-", ms=3, label="procedural")
    ax[0].set_ylabel("hem − pelvis, forward (mm)")
    ax[0].legend()
    ax[1].plot(t, 1e3 * h, label="simulated")
    ax[1].plot(tp, 1e3 * ph, "o-", ms=3, label="procedural")
    ax[1].set_ylabel("hem − pelvis, height (mm)")
    ax[2].plot(ts, speed, color="k")
    ax[2].set_ylabel("pelvis speed (m/s)")
    ax[2].set_xlabel("time (s)")
    for a in ax:
        if stop is not None:
            a.axvline(stop, color="grey", ls="--")
    fig.suptitle(f"{name}: the hem against the pelvis (dashed: the walker stops)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pairs", nargs="+", help="PHYS_SUBJECT:PROC_SUBJECT folder pairs")
    ap.add_argument("--img-dir", type=Path, default=ROOT / "docs" / "img")
    ap.add_argument("--every", type=int, default=3, help="procedural hem sampled every k-th frame (default 3)")
    args = ap.parse_args()
    runtime.setup()
    for pair in args.pairs:
        a, b = pair.split(":")
        print(json.dumps(evaluate(Path(a), Path(b), args.img_dir, args.every)), flush=True)


if __name__ == "__main__":
    main()
