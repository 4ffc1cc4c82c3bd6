"""Stage 0 on the embedded Anny body: solve time, memory, fit errors, off-surface checks, storage.

Cases: the torch-stencil path (naive on a CPU) against the numba path at 64³, then the numba path
at 128³ and 256³ (one run each: a 256³ solve is too long to repeat five times). Prints the timing
table of benchmarks/_common.py, then one line of facts per resolution. ``--quick`` stops at 128.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from _common import print_header, row, time_median  # noqa: E402

from fite import runtime  # noqa: E402
from fite.geometry.mesh import vertex_normals  # noqa: E402
from fite.geometry.sampling import sample_surface  # noqa: E402
from fite.skinning import SkinningConfig, solve_skinning_field  # noqa: E402
from fite.skinning.io import load_skinning_field, save_skinning_field  # noqa: E402


def off_surface_checks(body, field) -> dict[str, float]:
    """The skinning field's off-surface checks on a solved field (worst case over the sampled points)."""
    pose = field.canonical_pose
    v = body.posed_vertices(pose).numpy()
    n = vertex_normals(v, body.faces.numpy())
    jts = body.kinematics(pose).joints[0].numpy()
    ji = body.joint_index
    facts = {}
    for side in ("left", "right"):
        e, w = jts[ji(f"{side}_elbow")], jts[ji(f"{side}_wrist")]
        axis = (w - e) / np.linalg.norm(w - e)
        t = (v - e) @ axis / np.linalg.norm(w - e)
        radial = np.linalg.norm((v - e) - np.outer((v - e) @ axis, axis), axis=1)
        ring = (np.abs(t - 0.5) < 0.1) & (radial < 0.08)  # forearm vertices around mid-bone
        pts = v[ring] + 0.05 * n[ring]
        wq = field.query(torch.from_numpy(pts)).numpy()
        s = wq[:, ji(f"{side}_elbow")] + wq[:, ji(f"{side}_wrist")]
        facts[f"{side}_forearm_min"] = float(s.min())
    worst_sum, worst_share = 1.0, 0.0
    hip = (jts[ji("left_hip")] + jts[ji("right_hip")]) / 2
    knee = (jts[ji("left_knee")] + jts[ji("right_knee")]) / 2
    midline = (np.abs(v[:, 0] - hip[0]) < 0.01) & (v[:, 1] < hip[1]) & (v[:, 1] > knee[1])
    crotch = v[midline, 1].min()  # lowest body point on the mid-plane above the knees
    for frac in (0.25, 0.5, 0.75):  # below the crotch, midway between the thighs
        p = hip.copy()
        p[1] = crotch + frac * (knee[1] - crotch)
        wq = field.query(torch.from_numpy(p[None])).numpy()[0]
        L = wq[ji("left_hip")] + wq[ji("left_knee")]
        R = wq[ji("right_hip")] + wq[ji("right_knee")]
        worst_sum = min(worst_sum, L + R)
        worst_share = max(worst_share, max(L, R) / max(L + R, 1e-12))
    facts["thighs_min_sum"] = float(worst_sum)
    facts["thighs_max_share"] = float(worst_share)
    return facts


def storage_check(body, field, tmp: Path) -> dict[str, float]:
    v = body.posed_vertices(field.canonical_pose).numpy()
    surf = np.concatenate([v, sample_surface(v, body.faces.numpy(), 200_000, rng=0).points])
    t0 = time.perf_counter()
    info = save_skinning_field(tmp / "f.npz", field, surf)
    t_save = time.perf_counter() - t0
    t0 = time.perf_counter()
    dec = load_skinning_field(tmp / "f.npz", body=body)
    t_load = time.perf_counter() - t0
    rng = np.random.default_rng(5)
    M = 1_000_000
    s = sample_surface(v, body.faces.numpy(), M, rng=7).points
    d = rng.standard_normal((M, 3))
    near = s + (0.1 * rng.uniform(0, 1, (M, 1))) * d / np.linalg.norm(d, axis=1, keepdims=True)
    c, E = field.centre.numpy(), field.side
    anywhere = c + E * rng.uniform(-0.5, 0.5, (M, 3))
    errs = []
    for pts in (near, anywhere):
        e = 0.0
        for a in range(0, M, 100_000):
            x = torch.from_numpy(pts[a : a + 100_000]).float()
            e = max(e, float((dec.query(x) - field.query(x)).abs().max()))
        errs.append(e)
    return {"MB": info["bytes"] / 1e6, "fine_bricks": info["bricks"],
            "brick_fraction": info["brick_fraction"], "err_near": errs[0], "err_cube": errs[1],
            "save_s": t_save, "load_s": t_load}


def main() -> None:
    runtime.setup()
    from fite.body.anny import default_body

    quick = "--quick" in sys.argv
    body = default_body()
    print_header()
    cfg64 = SkinningConfig(resolution=64)
    solve_skinning_field(body, cfg64)  # warm-up: numba compile/cache load
    t_torch = time_median(
        lambda: solve_skinning_field(body, SkinningConfig(resolution=64, backend="torch")),
        repeats=1, warmup=0)
    t_numba = time_median(lambda: solve_skinning_field(body, cfg64), repeats=3, warmup=0)
    J = body.num_joints
    print(row("skinning", "torch stencils (naive)", f"64^3 x {J}", "cpu", t_torch, J, None))
    print(row("skinning", "numba stencils", f"64^3 x {J}", "cpu", t_numba, J, t_torch))
    facts = []
    for R in (128,) if quick else (128, 256):
        res = solve_skinning_field(body, SkinningConfig(resolution=R))
        s = res.stats
        print(row("skinning", "numba cascade, 24 channels", f"{R}^3 x {J}", "cpu", s.seconds, J, "-"))
        off = off_surface_checks(body, res.field)
        with tempfile.TemporaryDirectory() as tmp:
            st = storage_check(body, res.field, Path(tmp))
        facts.append(
            f"R={R}: solve {s.seconds:.1f} s wall, {s.cpu_seconds:.1f} s cpu, peak RSS "
            f"{s.peak_rss_gb:.2f} GB, iterations {s.iterations} at {s.levels}, residual "
            f"{s.residual:.1e}; surface error {s.surface_error_vertices:.5f} (vertices) "
            f"{s.surface_error_samples:.5f} (held-out); |dw/dn| ratio "
            f"{s.normal_derivative_ratio:.3f} (area-uniform), {s.normal_derivative_ratio_vertices:.3f} "
            f"(per vertex); filled {s.filled_voxels}; off-surface "
            + ", ".join(f"{k} {v:.3f}" for k, v in off.items())
            + "; stored " + ", ".join(f"{k} {v:.4g}" for k, v in st.items())
        )
        del res
    for f in facts:
        print("# " + f)


if __name__ == "__main__":
    main()
