"""PNG slices of a skinning field coloured by dominant joint (front and side planes, as the paper's
Fig. 5): the colour is the dominant joint's, darkened where no joint dominates; vertices near the
plane are drawn white.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from fite.skinning.field import SkinningField
from fite.viz.image import save_png

# 24 well-separated colours (then repeated), RGB
PALETTE = np.array(
    [
        [230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48],
        [145, 30, 180], [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212],
        [0, 128, 128], [220, 190, 255], [170, 110, 40], [255, 250, 200], [128, 0, 0],
        [170, 255, 195], [128, 128, 0], [255, 215, 180], [0, 0, 128], [128, 128, 128],
        [255, 99, 71], [0, 191, 255], [154, 205, 50], [186, 85, 211],
    ],
    dtype=np.float64,
)
PLANE_TOL = 0.01  # metres: vertices this close to a slice plane are drawn on it


def slice_image(field: SkinningField, v_c: np.ndarray, axis: int, *, size: int = 256) -> np.ndarray:
    """(size, size, 3) uint8 picture of the plane through the bbox centre normal to ``axis``.

    ``axis`` 2 is the front view (x right-to-left as seen from the front is kept as +x to the
    right), 0 the side view (z to the right); y points up in both.
    """
    c = field.centre.detach().cpu().numpy()
    E = field.side
    t = (np.arange(size) + 0.5) / size * E - E / 2
    horiz = 0 if axis == 2 else 2
    hh, vv = np.meshgrid(t, t[::-1])  # rows from top (high y) to bottom
    pts = np.tile(c, (size * size, 1))
    pts[:, horiz] += hh.ravel()
    pts[:, 1] += vv.ravel()
    with torch.no_grad():
        w = field.query(torch.from_numpy(pts).to(field.grid.device)).cpu().numpy()
    dom = w.argmax(1)
    img = PALETTE[dom % len(PALETTE)] * (0.35 + 0.65 * w.max(1, keepdims=True))
    near = np.abs(v_c[:, axis] - c[axis]) < PLANE_TOL
    px = ((v_c[near, horiz] - c[horiz] + E / 2) / E * size).astype(int)
    py = size - 1 - ((v_c[near, 1] - c[1] + E / 2) / E * size).astype(int)
    ok = (px >= 0) & (px < size) & (py >= 0) & (py < size)
    img = img.reshape(size, size, 3)
    img[py[ok], px[ok]] = 255.0
    return np.clip(img, 0, 255).astype(np.uint8)


def save_slices(field: SkinningField, v_c: np.ndarray, out_dir: Path, *, prefix: str) -> list[Path]:
    """Write ``<prefix>_front.png`` and ``<prefix>_side.png`` into ``out_dir``; return the paths."""
    paths = []
    for name, axis in (("front", 2), ("side", 0)):
        path = Path(out_dir) / f"{prefix}_{name}.png"
        save_png(path, slice_image(field, v_c, axis, size=max(field.resolution, 128)))
        paths.append(path)
    return paths
