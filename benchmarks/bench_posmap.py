"""Stage 2 posmaps on a realistic template: per-pose time split into LBS / gather / raster.

Template: the embedded Anny body at its canonical pose, the largest faces split 1→4 until about
50k faces (weights of new vertices averaged along the edges). For each posmap size (128², 256²) and
batch size (1, 16) it times
  - ``lbs``: :meth:`PosmapTemplate.posed_vertices` (forward LBS of the cached rest-pose vertices),
  - ``gather``: :func:`gather_posmaps` at the fixed rasterisation,
  - ``raster``: :func:`rasterize_template` of the canonical template into the 4 views (numba),
  - ``pose: lbs+gather``: fite's per-pose path,
  - ``pose: lbs+raster+gather``: the naive path that re-rasterises every pose with the same
    (fastest) rasteriser, as the published OpenGL script redraws the template every frame.
``ratio_vs_naive`` of the fite path is naive time / fite time (target ≥ 2×); ``items_per_s`` is
posmaps (4 views of one pose) per second (target ≥ 100 at 256²). Each case prints its median, then
the whole table again with the best of the repeats, which is the less disturbed number when other
jobs load the CPU. ``--quick`` runs 128² only with fewer repeats; ``--threads N`` sets torch's
thread count (default 1, as in a data-loader worker).
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

sys.path.insert(0, str(Path(__file__).parent))
from _common import print_header, row  # noqa: E402

from fite import runtime  # noqa: E402
from fite.posmap import PosmapTemplate, gather_posmaps, rasterize_template  # noqa: E402

TARGET_FACES = 50_000


def realistic_template():
    """(v_c, faces, w, body): canonical Anny with its largest faces subdivided to ~50k faces."""
    from fite.body.anny import build_anny

    body = build_anny().body
    v = body.posed_vertices(body.canonical_pose(15.0)).numpy()
    f = body.faces.numpy()
    w = body.weights.numpy()
    mesh = trimesh.Trimesh(v, f, process=False)
    n_split = (TARGET_FACES - len(f)) // 3  # each split face becomes 4
    largest = np.argsort(-mesh.area_faces)[:n_split]
    v2, f2, attr = trimesh.remesh.subdivide(v, f, face_index=largest, vertex_attributes={"w": w})
    w2 = attr["w"] / attr["w"].sum(1, keepdims=True)
    return (torch.from_numpy(v2).float(), torch.from_numpy(f2.astype(np.int64)),
            torch.from_numpy(w2).float(), body)


def random_poses(body, batch: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    pose = body.tpose.float() + 0.3 * torch.randn(batch, body.num_joints, 3, generator=g)
    return pose


def time_both(fn, repeats: int) -> tuple[float, float]:
    """(median, min) wall seconds; the min is the least disturbed by other jobs on the CPU."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def bench_size(v_c, faces, w, body, size: int, repeats: int) -> tuple[list[str], list[str]]:
    """Rows (median, min) for one posmap size."""
    tmpl = PosmapTemplate.build(v_c, faces, w, body, size=size)
    med, best = [], []
    raster = time_both(
        lambda: rasterize_template(v_c, faces, tmpl.views, tmpl.framing, size), max(5, repeats // 3)
    )
    tag = f"{size}x{size}"
    for out, t in zip((med, best), raster, strict=True):
        out.append(row("posmap", "raster (4 views, numba)", tag, "cpu", t, 1, "-"))
    for batch in (1, 16):
        pose = random_poses(body, batch)
        x_d = tmpl.posed_vertices(pose)
        buf = gather_posmaps(tmpl.raster, x_d)
        lbs = time_both(lambda p=pose: tmpl.posed_vertices(p), repeats)
        gather = time_both(lambda x=x_d: gather_posmaps(tmpl.raster, x), repeats)
        reuse = time_both(lambda x=x_d, b=buf: gather_posmaps(tmpl.raster, x, out=b), repeats)
        bt = f"{tag} B={batch}"
        for i, out in enumerate((med, best)):
            t_r, t_l, t_g, t_b = raster[i], lbs[i], gather[i], reuse[i]
            naive = t_l + batch * t_r + t_g
            out.append(row("posmap", "lbs", bt, "cpu", t_l, batch, "-"))
            out.append(row("posmap", "gather", bt, "cpu", t_g, batch, batch * t_r + t_g))
            out.append(row("posmap", "gather (out= buffer)", bt, "cpu", t_b, batch, "-"))
            out.append(row("posmap", "pose: lbs+raster+gather", bt, "cpu", naive, batch, None))
            out.append(row("posmap", "pose: lbs+gather", bt, "cpu", t_l + t_g, batch, naive))
    covered = tmpl.raster.num_covered
    note = (f"# {tag}: {covered} covered pixels over 4 views ({covered / (4 * size * size):.1%}),"
            f" framing scale {tmpl.framing.scale:.3f}")
    return [note] + med, [note] + best


def main(argv: list[str]) -> None:
    # One torch thread by default: a DataLoader worker runs with one, and on a loaded 2-core CPU an
    # OpenMP barrier waits out other jobs' time slices. ``--threads N`` overrides.
    threads = int(argv[argv.index("--threads") + 1]) if "--threads" in argv else 1
    runtime.setup(num_threads=threads)
    quick = "--quick" in argv
    repeats = 7 if quick else 15
    v_c, faces, w, body = realistic_template()
    print_header()
    print(f"# template: {len(v_c)} vertices, {len(faces)} faces, {body.num_joints} joints")
    print("# items = posmaps (4 views of one pose); gather's ratio = (raster+gather)/gather")
    best_rows = []
    for size in (128,) if quick else (128, 256):
        med, best = bench_size(v_c, faces, w, body, size, repeats)
        print("\n".join(med))
        best_rows += best
    print(f"# the same cases, best of {repeats} (least disturbed by other jobs on a shared CPU):")
    print("\n".join(best_rows))


if __name__ == "__main__":
    main(sys.argv[1:])
