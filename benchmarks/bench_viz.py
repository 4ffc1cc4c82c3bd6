"""Pictures: numba z-buffer rasteriser vs the vectorised numpy reference, and a full shaded body render."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import print_header, row, time_median  # noqa: E402

from fite import runtime  # noqa: E402
from fite.geometry.raster import rasterize_triangles, rasterize_triangles_reference  # noqa: E402
from fite.viz import View, frame_views, project, render_mesh  # noqa: E402


def main() -> None:
    runtime.setup()
    from fite.body.anny import default_body

    body = default_body()
    v = body.vertices.numpy()
    f = body.faces.numpy()
    view = View.named("front")
    print_header()
    # Small case where the numpy reference fits in memory: every 20th face at 64x64.
    size = 64
    framing = frame_views(v, [view], size, 0.05)
    uvz = project(v, view, framing, size)
    fs = f[::20]
    t_ref = time_median(lambda: rasterize_triangles_reference(uvz, fs, size), repeats=3)
    t_nb = time_median(lambda: rasterize_triangles(uvz, fs, size), repeats=5)
    case = f"F={len(fs)} {size}x{size}"
    print(row("viz", "raster numpy reference", case, "cpu", t_ref, 1, None))
    print(row("viz", "raster numba z-buffer", case, "cpu", t_nb, 1, t_ref))
    size = 512
    framing = frame_views(v, [view], size, 0.05)
    t_full = time_median(lambda: render_mesh(v, f, view, size=size, framing=framing, supersample=1), repeats=5)
    print(row("viz", "shaded body render", f"F={len(f)} {size}x{size}", "cpu", t_full, 1, "-"))


if __name__ == "__main__":
    main()
