"""Stage 1 evaluation: the quality numbers of a subject's trained template.

Usage: ``python benchmarks/eval_template.py data/<subject> [--template PATH] [--quick]``

Reads ``fite/template.npz`` (from ``fite template``), ``fite/skinning.npz``, ``fite/gt_canonical.npz``
(the ground-truth canonical clothed surface of a synthetic subject: ``scan_v``, ``scan_f``,
``transl``) and the training frames, and prints one JSON object:

- ``chamfer_template`` / ``chamfer_body`` / ``chamfer_ratio``: canonical Chamfer (paper protocol,
  ``fite.eval.paper_metrics``, 100k samples) of the template and of the minimal canonical body to the
  GT canonical surface (target: ratio ≤ 0.5);
- ``iou_uniform``: IoU with the GT volume on 200k uniform samples in the field's cube;
  ``iou_near2cm``: on 200k samples uniform in the volume within 2 cm of the GT surface (targets ≥ 0.9,
  0.95);
- ``euler``, ``closed``, ``components``, ``genus``: topology of the template mesh;
  ``knee_segment_inside``: fraction of 19 points on the canonical knee-to-knee segment inside it;
- ``posed_chamfer``: per training frame, Chamfer (paper protocol, 50k samples) of the template
  LBS-posed with its own weights (``weights_mesh``) to the training scan, and their mean;
- ``corr_within_1mm``: per frame, the fraction of 20k points sampled on the posed minimal body
  (true canonical point known) with a valid candidate within 1 mm of it (target ≥ 0.97);
  ``scan_points_with_valid``: the fraction of 20k posed scan points with at least one valid candidate;
- ``stats``: the timings ``fite template`` stored (wall time per outfit = ``total_s``).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from fite import runtime


def _euler(f: np.ndarray, num_vertices: int) -> int:
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return int(num_vertices - len(np.unique(e, axis=0)) + len(f))


def _boundary_edges(f: np.ndarray) -> int:
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return int((counts != 2).sum())


def _uniform_in_band(v: np.ndarray, f: np.ndarray, width: float, n: int, rng) -> np.ndarray:
    """(n, 3) points uniform in volume within ``width`` of the mesh surface: uniform points in the
    mesh's bbox grown by ``width``, kept when their unsigned distance (igl, exact) is ≤ width.
    (Surface points pushed by a uniform random radius would crowd the surface, where the density of
    signed distances diverges, and turn the IoU into a sub-millimetre test.)"""
    import igl

    lo, hi = v.min(0) - width, v.max(0) + width
    out: list[np.ndarray] = []
    while sum(len(o) for o in out) < n:
        q = lo + rng.random((4 * n, 3)) * (hi - lo)
        d2 = igl.point_mesh_squared_distance(q, v, f)[0]
        out.append(q[d2 <= width * width])
    return np.concatenate(out)[:n]


def _components(v: np.ndarray, f: np.ndarray) -> int:
    """Connected components of the vertex graph (an unused vertex counts as one)."""
    from fite.geometry.mesh import connected_components

    return connected_components(len(v), np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]))[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("subject")
    ap.add_argument("--template", help="template npz (default <subject>/fite/template.npz)")
    ap.add_argument("--quick", action="store_true", help="skip the correspondence checks")
    args = ap.parse_args()
    runtime.setup()

    from fite.data import NEEDS, Subject
    from fite.eval import paper_metrics
    from fite.geometry.occupancy import OccupancyQuery
    from fite.geometry.sampling import sample_surface
    from fite.skinning import load_skinning_field
    from fite.template.config import INIT_JOINTS
    from fite.template.correspondence import (
        FieldSampler,
        bone_transforms,
        find_correspondences,
        init_joint_indices,
    )
    from fite.template.io import load_template, posed_template

    t_start = time.perf_counter()
    subj = Subject(args.subject)
    body = subj.body
    tpl = load_template(args.template or subj.artefact_dir / "template.npz", body=body)
    v, f = np.asarray(tpl["verts_mesh"], np.float64), np.asarray(tpl["faces_mesh"], np.int64)
    w_mesh = np.asarray(tpl["weights_mesh"], np.float32)
    field = load_skinning_field(subj.artefact_dir / "skinning.npz", body=body)
    gt = np.load(subj.artefact_dir / "gt_canonical.npz")
    gv, gf = gt["scan_v"] - gt["transl"], gt["scan_f"]
    cp = field.canonical_pose.double()
    bv = body.posed_vertices(cp).detach().numpy().astype(np.float64)
    bf = body.faces.numpy()
    out: dict = {"subject": subj.name, "vertices": len(v), "faces": len(f)}

    m_t = paper_metrics(gv, gf, v, f, num_samples=100_000)
    m_b = paper_metrics(gv, gf, bv, bf, num_samples=100_000)
    out.update(chamfer_template=m_t.chamfer, chamfer_body=m_b.chamfer,
               chamfer_ratio=m_t.chamfer / m_b.chamfer)

    rng = np.random.default_rng(0)
    lo = (field.centre - field.side / 2).numpy()
    q_u = lo + rng.random((200_000, 3)) * field.side
    q_n = _uniform_in_band(gv, gf, 0.02, 200_000, rng)
    og, ot = OccupancyQuery(gv, gf, accuracy=1.0), OccupancyQuery(v, f, accuracy=1.0)
    for name, q in (("uniform", q_u), ("near2cm", q_n)):
        a, b = og.inside(q), ot.inside(q)
        out[f"iou_{name}"] = float((a & b).sum() / (a | b).sum())

    chi = _euler(f, len(v))
    comps = _components(v, f)
    out.update(euler=chi, components=comps, boundary_edges=_boundary_edges(f),
               closed=_boundary_edges(f) == 0, genus=(2 * comps - chi) / 2)
    joints = body.kinematics(cp).joints[0].numpy()
    lk, rk = joints[body.joint_index("left_knee")], joints[body.joint_index("right_knee")]
    seg = lk + np.linspace(0.05, 0.95, 19)[:, None] * (rk - lk)
    out["knee_segment_inside"] = float(ot.inside(seg).mean())

    frames = list(subj.iter_frames("train", needs=NEEDS["template"]))
    posed = []
    for fr in frames:
        B = bone_transforms(body, torch.from_numpy(fr.pose).reshape(-1, 3).double(), cp)
        pv = posed_template(v, w_mesh, B)
        sv = np.asarray(fr.scan_v, np.float64) - np.asarray(fr.transl, np.float64)
        posed.append(paper_metrics(sv, fr.scan_f, pv, f, num_samples=50_000).chamfer)
    out["posed_chamfer"] = posed
    out["posed_chamfer_mean"] = float(np.mean(posed))

    if not args.quick:
        samp = FieldSampler(field)
        idx = init_joint_indices(body.joint_names, INIT_JOINTS)
        xc = torch.from_numpy(sample_surface(bv, bf, 20_000, rng=3).points).float()
        ok, scan_ok = [], []
        for fr in frames[::2]:
            B = bone_transforms(body, torch.from_numpy(fr.pose).reshape(-1, 3).double(), cp).float()
            T = (samp.query(xc) @ B.reshape(-1, 16)).reshape(-1, 4, 4)
            xd = (T[:, :3, :3] @ xc[:, :, None])[..., 0] + T[:, :3, 3]
            c = find_correspondences(samp, xd[None], B[None], idx)
            err = (c.x_c[0] - xc[:, None]).norm(dim=-1)
            ok.append(float(((err < 1e-3) & c.valid[0]).any(-1).float().mean()))
            sv = np.asarray(fr.scan_v, np.float64) - np.asarray(fr.transl, np.float64)
            pts = torch.from_numpy(sample_surface(sv, fr.scan_f, 20_000, rng=4).points).float()
            c2 = find_correspondences(samp, pts[None], B[None], idx)
            scan_ok.append(float(c2.valid[0].any(-1).float().mean()))
        out.update(corr_within_1mm=ok, scan_points_with_valid=scan_ok)

    if "stats" in tpl:
        out["stats"] = json.loads(str(tpl["stats"]))
    out["eval_s"] = time.perf_counter() - t_start
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
