"""Data stage: winding-number occupancy (libigl fast vs brute force) and Poisson meshes of 50k points.

Occupancy: the Anny body subdivided once (~107k faces), 1M queries half near the surface
(σ = 2.5 cm, as stage 1 samples) and half uniform in the padded bounding box; the brute-force
reference runs on a subset and its time is scaled to the same query count for the ratio.
Poisson: 50k area-uniform oriented samples of a posed Anny body at depths 8, 9, 10, with the
two-sided point-to-surface distances (200k samples each way), hands (dominant weight on a wrist
or hand joint) reported separately.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import print_header, row, time_median  # noqa: E402

from fite import runtime  # noqa: E402

HAND_JOINTS = ("left_wrist", "right_wrist", "left_hand", "right_hand")


def _queries(v: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    lo, hi = v.min(0) - 0.1, v.max(0) + 0.1
    near = v[rng.integers(0, len(v), n // 2)] + rng.normal(0, 0.025, (n // 2, 3))
    return np.concatenate([near, rng.uniform(lo, hi, (n - n // 2, 3))])


def bench_occupancy(body, repeats: int) -> None:
    import trimesh

    from fite.geometry.occupancy import OccupancyQuery, winding_number_reference

    mesh = trimesh.Trimesh(body.vertices.numpy(), body.faces.numpy(), process=False).subdivide()
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64)
    rng = np.random.default_rng(0)
    q = _queries(v, 1_000_000, rng)
    sub = q[rng.choice(len(q), 100, replace=False)]
    size = f"F={len(f)} N={len(q)}"
    t_build = time_median(lambda: OccupancyQuery(v, f), repeats=repeats)
    print(row("data", "winding BVH build", f"F={len(f)}", "cpu", t_build, len(f), "-"))
    t_ref = time_median(lambda: winding_number_reference(v, f, sub), repeats=1, warmup=0)
    t_ref_all = t_ref * len(q) / len(sub)
    print(
        row(
            "data",
            "winding brute force (naive)",
            f"F={len(f)} N={len(sub)}",
            "cpu",
            t_ref,
            len(sub),
            None,
        )
    )
    exact = winding_number_reference(v, f, sub)
    for accuracy in (2.0, 1.0):
        for threads in (1, 2):
            occ = OccupancyQuery(v, f, accuracy=accuracy, num_threads=threads)
            t = time_median(lambda occ=occ: occ.winding_number(q), repeats=repeats)
            err = np.abs(occ.winding_number(sub) - exact).max()
            print(
                row(
                    "data",
                    f"winding fast acc={accuracy:g} t={threads}",
                    size,
                    "cpu",
                    t,
                    len(q),
                    t_ref_all,
                )
                + f"  max_err={err:.1e}"
            )


def _two_sided(v_ref, f_ref, hand_vertex, v, f):
    import igl

    from fite.geometry.sampling import sample_surface

    s = sample_surface(v, f, 200_000, rng=1)
    d1, face1, _ = igl.point_mesh_squared_distance(s.points, v_ref, f_ref)
    g = sample_surface(v_ref, f_ref, 200_000, rng=2)
    d2, _, _ = igl.point_mesh_squared_distance(g.points, v, f)
    d = np.sqrt(np.concatenate([d1, d2]))
    hand = hand_vertex[f_ref[np.concatenate([face1, g.face_idx])]].any(1)
    return d, hand


def bench_poisson(body, repeats: int) -> None:
    import trimesh

    from fite.geometry.poisson import PoissonSettings, poisson_mesh
    from fite.geometry.sampling import sample_surface
    from fite.testing import random_pose

    pose = random_pose(body.num_joints, scale=0.4).to(body.vertices.dtype)
    v_b = body.posed_vertices(pose).numpy().astype(np.float64)
    f_b = body.faces.numpy().astype(np.int64)
    dominant = body.weights.numpy().argmax(1)
    hand_vertex = np.isin(dominant, [body.joint_index(j) for j in HAND_JOINTS])
    s = sample_surface(v_b, f_b, 50_000, rng=0)
    for depth, threads in ((8, 1), (9, 1), (10, 1), (9, 2)):
        settings = PoissonSettings(depth=depth, num_threads=threads)
        out = []
        t = time_median(
            lambda st=settings, out=out: out.append(poisson_mesh(s.points, s.normals, st)),
            repeats=repeats,
            warmup=0,
        )
        v, f = out[-1]
        d, hand = _two_sided(v_b, f_b, hand_vertex, v, f)
        tight = trimesh.Trimesh(v, f, process=False).is_watertight
        mm = lambda x: f"{x * 1e3:.2f}"
        print(
            row(
                "data",
                f"poisson depth={depth} t={threads}",
                f"N=50000 F={len(f)}",
                "cpu",
                t,
                len(s.points),
                "-",
            )
            + f"  watertight={tight} mean_mm={mm(d.mean())} p99_mm={mm(np.percentile(d, 99))}"
            f" body(mean,p99)=({mm(d[~hand].mean())},{mm(np.percentile(d[~hand], 99))})"
            f" hands(mean,p99,max)=({mm(d[hand].mean())},{mm(np.percentile(d[hand], 99))},"
            f"{mm(d[hand].max())})"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per case (median)")
    parser.add_argument("--skip-poisson", action="store_true")
    args = parser.parse_args()
    runtime.setup()
    from fite.body.anny import default_body

    body = default_body()
    print_header()
    bench_occupancy(body, args.repeats)
    if not args.skip_poisson:
        bench_poisson(body, args.repeats)


if __name__ == "__main__":
    main()
