"""|∂w/∂n| of the skinning field at the surface, measured independently of the solver.

Central finite differences of the stored field along the face normal (h = 2 mm) on area-uniform
surface samples, against the exact tangential gradient of the body's piecewise-linear weights on
each face. The solver's own figure takes the trilinear cell gradient at its held-out area samples
instead; its per-vertex figure over-weights densely meshed regions (Anny's head holds 31% of the
vertices, 8% of the area).

    python benchmarks/eval_skinning_normal.py [RESOLUTION]
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from fite import runtime
from fite.body.anny import default_body
from fite.geometry.sampling import sample_surface
from fite.skinning.solver import SkinningConfig, solve_skinning_field
from fite.skinning.surface import face_weight_gradients

STEP_M = 0.002
REGIONS = ("head", "left_hand", "left_foot", "spine2", "left_knee")


def main() -> None:
    runtime.setup(num_threads=2)
    res = int(sys.argv[1]) if len(sys.argv) > 1 else 128
    body = default_body()
    solved = solve_skinning_field(body, SkinningConfig(resolution=res))
    field = solved.field
    v = body.posed_vertices(field.canonical_pose).detach().numpy().astype(np.float64)
    f = body.faces.numpy()
    w = body.weights.numpy().astype(np.float64)
    samples = sample_surface(v, f, 200_000, rng=0)
    fi = samples.face_idx
    g_true = face_weight_gradients(v, f, w)[fi]  # (S, J, 3)
    a, b, c = v[f[fi, 0]], v[f[fi, 1]], v[f[fi, 2]]
    normal = np.cross(b - a, c - a)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)

    def query(x: np.ndarray) -> np.ndarray:
        return field.query(torch.as_tensor(x, dtype=torch.float32)).numpy().astype(np.float64)

    dn = np.abs(query(samples.points + STEP_M * normal) - query(samples.points - STEP_M * normal)) / (2 * STEP_M)
    gt = np.linalg.norm(g_true, axis=2)
    print(f"{res}^3: |dw/dn| / |grad_T w| on area-uniform samples {dn.mean() / gt.mean():.3f} "
          f"(solver's trilinear figure {solved.stats.normal_derivative_ratio:.3f}, per vertex "
          f"{solved.stats.normal_derivative_ratio_vertices:.3f})")
    dominant = w[f[fi, 0]].argmax(1)
    for name in REGIONS:
        m = dominant == body.joint_names.index(name)
        print(f"  {name:<10} {100 * m.mean():5.1f}% of the area, ratio {dn[m].mean() / gt[m].mean():.2f}")


if __name__ == "__main__":
    main()
