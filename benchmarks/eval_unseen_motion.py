"""Unseen motions: how trained avatars do on scans of a motion they never saw, and why.

For each run, every subject is evaluated on the scans in ``SCANS/<subject>/test`` (a motion the run
never trained on, e.g. ``fite synth --split extrapolation --test-motion cmu_01_01.bvh``) and on the
run's own interpolation test split, with the paper protocol (Poisson meshes, bbox-normalised Chamfer,
S_cos) for the avatar, its base (LBS-posed template) and the naked body. It prints, per outfit, the
avatar/base ratio, the ratio to the avatar's own interpolation error, S_cos against the base's and
the worst frame's avatar/base ratio, and checks them against the targets (≤ 0.8× base, ≤ 3× the
interpolation error, S_cos ≥ base, no frame > 1.1× base).

``--diagnose`` also measures, per frame and body region (points grouped by their dominant joint),
what leaves the training distribution and what the error is made of:

- posmap values outside the per-pixel range of the subject's training posmaps (> 1 cm beyond it);
- pose features z (the U-Nets' pixel-aligned features at each point) farther from every training
  frame's than the training frames are from each other;
- residual magnitudes |s·R·r| against the largest seen at that point in training;
- point-to-scan distances of ablated predictions: the avatar, the base, base + corrector (no
  residual), the avatar with the residual of one region at a time replaced by zero, and the
  avatar fed the posmaps of the nearest training pose.

    python benchmarks/eval_unseen_motion.py RUN [RUN ...] --scans DIR [--frames 8] [--poisson-depth 8]
        [--diagnose] [--out docs/img/unseen] [--json out.json]
    python benchmarks/eval_unseen_motion.py --make-scans DIR --bvh cmu_01_01.bvh --frames 8  # scans first

A ``--bvh`` name that is not a file is looked up in ``mocap/`` of the shared data folder (``--data``,
by default ``shared/data`` beside the checkout).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
from _common import add_data_argument  # noqa: E402

from fite.avatar.animate import spaced_frames  # noqa: E402
from fite.avatar.model import AvatarModel, SubjectData, base_output, local_transforms  # noqa: E402
from fite.avatar.run import load_run  # noqa: E402
from fite.avatar.train import load_frames  # noqa: E402
from fite.data import Subject  # noqa: E402
from fite.geometry.knn import KDTree  # noqa: E402
from fite.geometry.poisson import PoissonSettings  # noqa: E402

REGIONS = {
    "head": ("head", "neck"),
    "torso": ("pelvis", "spine", "collar"),
    "arms": ("shoulder", "elbow"),
    "hands": ("wrist", "hand", "thumb", "index", "middle", "ring", "pinky", "finger"),
    "legs": ("hip", "knee"),
    "feet": ("ankle", "foot", "toe"),
}
TARGETS = {"avatar/base": 0.8, "avatar/interp": 3.0, "worst frame avatar/base": 1.1}
POSMAP_OOD_M = 0.01  # a posmap value counts as outside the training range beyond 1 cm of it


def joint_regions(names: list[str]) -> np.ndarray:
    """(J,) int64 region index (order of REGIONS) of each joint, by name; unknown joints → torso."""
    keys = list(REGIONS)
    out = np.full(len(names), keys.index("torso"), dtype=np.int64)
    for j, n in enumerate(names):
        low = n.lower()
        for r, words in enumerate(REGIONS.values()):
            if any(w in low for w in words):
                out[j] = r
                break
        if low in ("left_hip", "right_hip"):
            out[j] = keys.index("legs")
    return out


def point_regions(sd: SubjectData) -> np.ndarray:
    """(N,) region of each template point: its dominant joint's."""
    return joint_regions(list(sd.body.joint_names))[sd.weights.argmax(1).numpy()]


# ----------------------------------------------------------------------------------- forward parts
@torch.no_grad()
def forward_parts(model: AvatarModel, g: torch.Tensor, sd: SubjectData, pose: torch.Tensor,
                  posmap_pose: torch.Tensor | None = None) -> dict:
    """The avatar's ungated forward for one pose, with its posmaps and per-point pose features z."""
    model.eval()
    pose = pose[None].float()
    posmaps = sd.posmap.posmaps((pose if posmap_pose is None else posmap_pose[None]).float())
    out = model(posmaps, sd.grid[None], g[None], sd.points[None], local_transforms(sd, pose))
    z = model.pose_features(posmaps, sd.grid[None])[0].T  # (N, c_pose)
    return {"posmaps": posmaps[0], "z": z, "x_base": out.x_base[0], "res": out.residual[0], "x": out.x[0],
            "n": out.n[0]}


def _dist(x: np.ndarray, tree: KDTree) -> np.ndarray:
    return tree.query(x)[0]


# ----------------------------------------------------------------------------------- evaluation
def paper_rows(variants: dict, subjects, split_frames, poisson, samples, *, base_normals: bool = False) -> dict:
    """Per variant and subject: per-frame chamfer / cos of the avatar, its base and the naked body.

    ``variants`` maps a label to (model, feats, datas) of one run; the ground-truth, base and naked-body
    meshes of a frame are made once and shared by every variant (the base is the template's LBS pose,
    the same for every variant of a run). With ``base_normals`` each variant also gets a row
    "<label>, base normals": its points meshed with the base's normals instead of the normal head's.
    """
    from fite.avatar.animate import predict
    from fite.errors import MeshError
    from fite.eval import paper_metrics
    from fite.geometry.poisson import closed_poisson_mesh

    labels = list(variants) + ([f"{label}, base normals" for label in variants] if base_normals else [])
    out = {label: {} for label in labels}
    first = next(iter(variants.values()))
    for i, s in enumerate(subjects):
        accs = {label: {k: [] for k in ("frames", "chamfer", "cos", "chamfer_base", "cos_base",
                                        "chamfer_minimal", "cos_minimal")} for label in labels}
        sd0 = first[2][i]
        faces = sd0.body.faces.cpu().numpy()
        for fr in split_frames[i]:
            kw = {"num_samples": samples, "rng": 0}
            pose, transl = fr.pose[None], fr.transl[None]
            try:
                gt = closed_poisson_mesh((fr.points + fr.transl).numpy(), fr.normals.numpy(), poisson)
                pb = predict(first[0], first[1][i], sd0, pose, transl, base=True)
                mb = paper_metrics(*gt, *closed_poisson_mesh(pb.x[0].numpy(), pb.n[0].numpy(), poisson), **kw)
                v = (sd0.body.posed_vertices(fr.pose.double()) + fr.transl.double()).cpu().numpy()
                mm = paper_metrics(*gt, v, faces, **kw)
                ms = {}
                for label, (model, feats, datas) in variants.items():
                    pr = predict(model, feats[i], datas[i], pose, transl)
                    ms[label] = paper_metrics(*gt, *closed_poisson_mesh(pr.x[0].numpy(), pr.n[0].numpy(),
                                                                        poisson), **kw)
                    if base_normals:
                        ms[f"{label}, base normals"] = paper_metrics(
                            *gt, *closed_poisson_mesh(pr.x[0].numpy(), pb.n[0].numpy(), poisson), **kw)
            except MeshError as e:
                print(f"{s.name} {fr.name}: not evaluated ({e})")
                continue
            for label, m in ms.items():
                acc = accs[label]
                acc["frames"].append(fr.name)
                for k, val in (("chamfer", m.chamfer), ("cos", m.cos_sim), ("chamfer_base", mb.chamfer),
                               ("cos_base", mb.cos_sim), ("chamfer_minimal", mm.chamfer),
                               ("cos_minimal", mm.cos_sim)):
                    acc[k].append(float(val))
        for label in labels:
            out[label][s.name] = accs[label]
    return out


def summary(unseen: dict, interp: dict) -> list[dict]:
    rows = []
    for name, u in unseen.items():
        a, b = np.array(u["chamfer"]), np.array(u["chamfer_base"])
        if not len(a):
            print(f"{name}: no unseen-motion frame could be evaluated")
            continue
        ia = np.mean(interp[name]["chamfer"]) if name in interp else float("nan")
        rows.append({
            "subject": name, "frames": len(a), "minimal": 1e5 * np.mean(u["chamfer_minimal"]),
            "base": 1e5 * b.mean(), "avatar": 1e5 * a.mean(), "avatar/base": a.mean() / b.mean(),
            "interp": 1e5 * ia, "avatar/interp": a.mean() / ia,
            "cos": np.mean(u["cos"]), "cos_base": np.mean(u["cos_base"]),
            "cos_minimal": np.mean(u["cos_minimal"]),
            "worst frame avatar/base": float((a / b).max()), "worse frames": int((a > 1.1 * b).sum()),
            "interp_base": 1e5 * np.mean(interp[name]["chamfer_base"]) if name in interp else float("nan"),
            "interp_cos": np.mean(interp[name]["cos"]) if name in interp else float("nan"),
        })
    return rows


def print_summary(label: str, rows: list[dict]) -> None:
    print(f"\n## {label}\n")
    print("| outfit | naked body | base | avatar | avatar / base | interp. avatar (base) | avatar / interp. "
          "| S_cos avatar / base | worst frame avatar/base | frames > 1.1× base | targets met |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|:---|")
    for r in rows:
        ok = [r["avatar/base"] <= TARGETS["avatar/base"], r["avatar/interp"] <= TARGETS["avatar/interp"],
              r["cos"] >= r["cos_base"], r["worst frame avatar/base"] <= TARGETS["worst frame avatar/base"]]
        print(f"| {r['subject']} | {r['minimal']:.2f} ({r['cos_minimal']:.3f}) | {r['base']:.2f} | "
              f"{r['avatar']:.2f} | {r['avatar/base']:.2f}× | {r['interp']:.3f} ({r['interp_base']:.3f}) | "
              f"{r['avatar/interp']:.1f}× | {r['cos']:.3f} / {r['cos_base']:.3f} | "
              f"{r['worst frame avatar/base']:.2f}× | {r['worse frames']}/{r['frames']} | "
              f"{sum(ok)}/4 {'yes' if all(ok) else 'no'} |")


# ----------------------------------------------------------------------------------- diagnosis
@torch.no_grad()
def diagnose_subject(model, g, sd, train_frames, frames) -> dict:
    """Per frame and region: OOD measures and ablation distances (means over the region's points)."""
    regions = point_regions(sd)
    keys = list(REGIONS)
    train = [forward_parts(model, g, sd, f.pose) for f in train_frames]
    pm = torch.stack([t["posmaps"] for t in train])  # (T, K, 3, H, W)
    lo, hi = pm.amin(0), pm.amax(0)
    mask = sd.posmap.raster.mask  # (K, H, W)
    Z = torch.stack([t["z"] for t in train])  # (T, N, C)
    res_train = torch.stack([t["res"].norm(dim=-1) for t in train])  # (T, N)
    res_max = res_train.amax(0)
    # leave-one-out nearest-neighbour distance of each training frame's features, per point
    D = torch.cdist(Z.permute(1, 0, 2), Z.permute(1, 0, 2))  # (N, T, T)
    D = D + torch.eye(len(train))[None] * 1e9
    loo = D.amin(2).median(1).values  # (N,)
    train_poses = torch.stack([f.pose for f in train_frames])
    out = []
    for fr in frames:
        gt = (fr.points).numpy()  # translation removed, as the forward's output
        tree = KDTree(gt)
        fp = forward_parts(model, g, sd, fr.pose)
        excess = torch.clamp(torch.maximum(lo - fp["posmaps"], fp["posmaps"] - hi), min=0).amax(1)  # (K, H, W)
        ood_px = (excess > POSMAP_OOD_M) & mask
        # per point: the largest excess at its projection in any view
        ex_pt = F.grid_sample(excess[:, None], sd.grid[:, :, None, :], align_corners=False)[:, 0, :, 0].amax(0)
        z_nn = torch.cdist(fp["z"][:, None], Z.permute(1, 0, 2))[:, 0].amin(1)  # (N,)
        novelty = (z_nn / loo.clamp_min(1e-12)).numpy()
        res = fp["res"].norm(dim=-1)
        variants = {"avatar": fp["x"], "base": base_output(sd, fr.pose[None].float())[0][0],
                    "base+corrector": fp["x_base"]}
        for r, name in enumerate(keys):
            sel = torch.from_numpy(regions == r)
            if sel.any():
                x = fp["x"].clone()
                x[sel] = fp["x_base"][sel]
                variants[f"no residual: {name}"] = x
        # the posmaps of the nearest training pose (geodesic sum over joints)
        from fite.body.rotations import axis_angle_to_matrix, geodesic_angle

        Ra, Rt = axis_angle_to_matrix(fr.pose.double()[None]), axis_angle_to_matrix(train_poses.double())
        nearest = int(geodesic_angle(Ra, Rt)[:, 1:].sum(1).argmin())
        variants["avatar, nearest training posmap"] = forward_parts(model, g, sd, fr.pose,
                                                                    train_frames[nearest].pose)["x"]
        d = {k: _dist(v.numpy(), tree) for k, v in variants.items()}
        s2m = {k: tree_s2m(v.numpy(), gt) for k, v in variants.items()}
        entry = {"frame": fr.name, "posmap_ood_px_frac": float(ood_px.sum() / mask.sum()),
                 "posmap_excess_cm_mean_ood": float(excess[ood_px].mean() * 100) if ood_px.any() else 0.0,
                 "chamfer_proxy": {k: float(np.mean(d[k] ** 2) + np.mean(s2m[k] ** 2)) for k in variants},
                 "regions": {}}
        for r, name in enumerate(keys):
            sel = regions == r
            if not sel.any():
                continue
            entry["regions"][name] = {
                "points": int(sel.sum()),
                "m2s_mm": {k: float(1e3 * d[k][sel].mean()) for k in variants},
                "posmap_ood_frac": float((ex_pt.numpy()[sel] > POSMAP_OOD_M).mean()),
                "feature_novelty_median": float(np.median(novelty[sel])),
                "residual_mm": float(1e3 * res.numpy()[sel].mean()),
                "residual_train_max_mm": float(1e3 * res_max.numpy()[sel].mean()),
                "residual_over_train_max_frac": float((res.numpy()[sel] > res_max.numpy()[sel]).mean()),
            }
        entry["_arrays"] = {"novelty": novelty, "excess": ex_pt.numpy(), "res": res.numpy(),
                            "res_max": res_max.numpy(), "d_avatar": d["avatar"], "d_base": d["base"],
                            "x": fp["x"].numpy(), "n": fp["n"].numpy(), "x_b": variants["base"].numpy(),
                            "gt": gt, "gt_n": fr.normals.numpy()}
        out.append(entry)
    return {"frames": out, "train_feature_loo_median": float(loo.median())}


def tree_s2m(x: np.ndarray, gt: np.ndarray) -> np.ndarray:
    return KDTree(x).query(gt)[0]


def region_table(label: str, diag: dict) -> None:
    """Mean over frames of each region's point-to-scan distance (mm) per variant and OOD measures."""
    print(f"\n### {label}: per region (means over frames)\n")
    keys = [k for k in REGIONS if any(k in f["regions"] for f in diag["frames"])]
    print("| region | points | avatar mm | base mm | base+corrector mm | this region's residual off mm | "
          "posmap OOD | feature novelty | residual mm (train max) | > train max |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for k in keys:
        fs = [f["regions"][k] for f in diag["frames"] if k in f["regions"]]

        def m(key: str, var: str | None = None, fs=fs) -> float:
            return float(np.mean([f[key][var] if var else f[key] for f in fs]))
        print(f"| {k} | {fs[0]['points']} | {m('m2s_mm', 'avatar'):.2f} | {m('m2s_mm', 'base'):.2f} | "
              f"{m('m2s_mm', 'base+corrector'):.2f} | {m('m2s_mm', f'no residual: {k}'):.2f} | "
              f"{100 * m('posmap_ood_frac'):.0f}% | {m('feature_novelty_median'):.2f} | "
              f"{m('residual_mm'):.2f} ({m('residual_train_max_mm'):.2f}) | "
              f"{100 * m('residual_over_train_max_frac'):.0f}% |")
    variants = list(diag["frames"][0]["chamfer_proxy"])
    print("\npoint Chamfer proxy ×1e5 (m², squared distances, both ways), mean over frames:")
    for v in variants:
        print(f"  {v:<36} {1e5 * np.mean([f['chamfer_proxy'][v] for f in diag['frames']]):.3f}")
    print("frames: " + ", ".join(f"{f['frame']} OOD px {100 * f['posmap_ood_px_frac']:.0f}%" for f in diag["frames"]))


def figure(path: Path, rows: list[tuple[str, dict]]) -> None:
    """Per row (one frame): avatar error, base error, feature novelty, residual / train max."""
    from fite.viz import contact_sheet, frame_views, parse_views, render_points, save_png
    from fite.viz.render import error_colors

    view = parse_views("front")[0]
    imgs, labels = [], []
    for label, e in rows:
        a = e["_arrays"]
        fr = frame_views([a["x"], a["gt"]], [view], 256)
        imgs += [render_points(a["x"], a["n"], colors=error_colors(a["d_avatar"], 0.02), view=view, size=256,
                               framing=fr, ambient=0.6),
                 render_points(a["x_b"], None, colors=error_colors(a["d_base"], 0.02), view=view, size=256,
                               framing=fr, ambient=0.6),
                 render_points(a["x"], a["n"], colors=error_colors(np.clip(a["novelty"], 0, 4), 4.0), view=view,
                               size=256, framing=fr, ambient=0.6),
                 render_points(a["x"], a["n"], colors=error_colors(a["res"] / np.maximum(a["res_max"], 1e-6), 3.0),
                               view=view, size=256, framing=fr, ambient=0.6),
                 render_points(a["gt"], a["gt_n"], view=view, size=256, framing=fr)]
        labels += [f"{label} avatar error 0-2 cm ({1e3 * a['d_avatar'].mean():.1f} mm)",
                   f"base error ({1e3 * a['d_base'].mean():.1f} mm)", "feature novelty 0-4",
                   "residual / training max 0-3", "scan"]
    save_png(path, contact_sheet(imgs, ncols=5, labels=labels,
                                 title="unseen motion: where the error sits and what left the training range"))


def strip(obj):
    if isinstance(obj, dict):
        return {k: strip(v) for k, v in obj.items() if k != "_arrays"}
    if isinstance(obj, list):
        return [strip(v) for v in obj]
    return obj


def make_scans(out: Path, bvh: Path, frames: int, outfits: list[str]) -> int:
    from fite.cli import main as fite

    for o in outfits:
        rc = fite(["synth", "--out", str(out / o), "--outfit", o, "--split", "extrapolation", "--procedural",
                   "walk", "--frames", "1", "--test-motion", str(bvh), "--test-frames", str(frames),
                   "--poisson-depth", "8", "--points", "20000", "--no-progress"])
        if rc:
            return rc
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", type=Path, nargs="*")
    p.add_argument("--scans", type=Path, help="folder with <subject>/test/*.npz of the unseen motion")
    p.add_argument("--frames", type=int, default=8, help="unseen-motion frames per subject")
    p.add_argument("--interp-frames", type=int, default=2, help="interpolation test frames per subject")
    p.add_argument("--interp-scans", type=Path,
                   help="take the interpolation frames from <dir>/<subject>/test instead of the run's own")
    p.add_argument("--poisson-depth", type=int, default=8)
    p.add_argument("--samples", type=int, default=100_000)
    p.add_argument("--diagnose", action="store_true")
    p.add_argument("--base-normals", action="store_true",
                   help="also mesh each variant's points with the base's normals (isolates the normal head)")
    p.add_argument("--out", type=Path, default=Path("docs/img"), help="folder of the figures")
    p.add_argument("--json", type=Path)
    p.add_argument("--variant", action="append", metavar="KEY=VALUE[,KEY=VALUE]",
                   help="inference settings to evaluate each run with (repeatable; '' = as trained)")
    p.add_argument("--make-scans", type=Path, metavar="DIR")
    p.add_argument("--bvh", type=Path)
    add_data_argument(p)
    p.add_argument("--outfits", nargs="+", default=["tights", "skirt", "long-dress"])
    a = p.parse_args()
    if a.bvh is not None and not a.bvh.is_file() and (a.data / "mocap" / a.bvh).is_file():
        a.bvh = a.data / "mocap" / a.bvh
    torch.set_flush_denormal(True)
    if a.make_scans:
        if a.bvh is None or not a.bvh.is_file():
            print(f"skipped: BVH {a.bvh} not found")
            return 0
        return make_scans(a.make_scans, a.bvh, a.frames, a.outfits)
    poisson = PoissonSettings(depth=a.poisson_depth, full_depth=min(PoissonSettings.full_depth, a.poisson_depth))
    blob = {}
    for run in a.runs:
        t0 = time.perf_counter()
        variants = {}
        for v in a.variant or [""]:
            sets = [x for x in v.split(",") if x]
            cfg, extra, model, feats, datas = load_run(run, overrides=sets)
            variants[v or "as trained"] = (model, feats, datas)
        base_model, base_feats, base_datas = next(iter(variants.values()))
        gt_cfg = dataclasses.replace(base_model.cfg, scan_points=0)
        subjects = [Subject(s) for s in extra["subjects"]]
        unseen = [spaced_frames(load_frames(Subject(a.scans / s.name), i, gt_cfg, split="test"), a.frames)
                  for i, s in enumerate(subjects)]
        interp_root = (lambda s: Subject(a.interp_scans / s.name)) if a.interp_scans else (lambda s: s)
        interp = [spaced_frames(load_frames(interp_root(s), i, gt_cfg, split="test"), a.interp_frames)
                  for i, s in enumerate(subjects)]
        u = paper_rows(variants, subjects, unseen, poisson, a.samples, base_normals=a.base_normals)
        it = paper_rows(variants, subjects, interp, poisson, a.samples, base_normals=a.base_normals)
        blob[str(run)] = {}
        for label in u:
            rows = summary(u[label], it[label])
            print_summary(f"{run} [{label}] on {a.scans} ({time.perf_counter() - t0:.0f} s)", rows)
            blob[str(run)][label] = {"unseen": u[label], "interp": it[label], "summary": rows}
        if a.diagnose:
            fig_rows = []
            cfg = base_model.cfg
            for i, (s, sd) in enumerate(zip(subjects, base_datas, strict=True)):
                train = load_frames(s, i, cfg, split="train")
                du = diagnose_subject(base_model, base_feats[i], sd, train, unseen[i])
                di = diagnose_subject(base_model, base_feats[i], sd, train, interp[i])
                region_table(f"{s.name}, unseen motion", du)
                region_table(f"{s.name}, interpolation", di)
                blob[str(run)][f"diagnosis_{s.name}"] = {"unseen": strip(du), "interp": strip(di)}
                worst = max(du["frames"], key=lambda f: f["chamfer_proxy"]["avatar"] / f["chamfer_proxy"]["base"])
                fig_rows += [(f"{s.name} {worst['frame']}", worst),
                             (f"{s.name} interp {di['frames'][0]['frame']}", di["frames"][0])]
            a.out.mkdir(parents=True, exist_ok=True)
            figure(a.out / f"unseen_{run.name}.png", fig_rows)
    if a.json:
        a.json.write_text(json.dumps(blob, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
