"""Saving and loading the canonical template (``data/<subject>/fite/template.npz``, method §3.8).

The npz holds the published keys (``verts_mesh``, ``faces_mesh``, ``weights_mesh``,
``verts_downsampled``, ``normals_downsampled``, ``weights_downsampled``; the T-pose body is in
``body.npz``) plus provenance: the body hash, the skinning field's settings, the stage settings and the timings.
A PLY of the mesh and a PNG (canonical + a few LBS-posed) go beside it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from fite._util.io import atomic_write, load_npz, save_npz
from fite.errors import DataError

FORMAT_VERSION = 1
KEYS = ("verts_mesh", "faces_mesh", "weights_mesh", "verts_downsampled", "normals_downsampled",
        "weights_downsampled")


def save_template(path: str | os.PathLike, result, *, body_hash: str, field_header: dict,
                  settings: dict) -> None:
    """Write a TemplateResult's arrays and provenance atomically."""
    arrays = {k: getattr(result, k) for k in KEYS}
    arrays.update(
        body_hash=np.array(body_hash, dtype=np.str_),
        field=np.array(json.dumps(field_header, sort_keys=True), dtype=np.str_),
        settings=np.array(json.dumps(settings, sort_keys=True), dtype=np.str_),
        extraction_frame=np.array(result.extraction_frame, dtype=np.str_),
        stats=np.array(json.dumps(result.stats, sort_keys=True), dtype=np.str_),
        format_version=np.int64(FORMAT_VERSION),
    )
    save_npz(path, arrays)


def load_template(path: str | os.PathLike, *, body=None) -> dict[str, np.ndarray]:
    """Read a template npz; refuse one made for another body (DataError, one line)."""
    z = load_npz(path)
    missing = [k for k in (*KEYS, "body_hash") if k not in z]
    if missing:
        raise DataError(f"{path}: missing field(s) {', '.join(missing)}; not a fite template")
    if body is not None and str(z["body_hash"]) != body.hash:
        raise DataError(f"{path}: field 'body_hash' is {z['body_hash']} but the body hashes to "
                        f"{body.hash}; re-run `fite template`")
    return z


def save_ply(path: str | os.PathLike, v: np.ndarray, f: np.ndarray) -> None:
    """Binary PLY of a triangle mesh, written atomically."""
    import trimesh

    data = trimesh.Trimesh(v, f, process=False).export(file_type="ply")
    with atomic_write(Path(path)) as fh:
        fh.write(data)


def posed_template(v_c: np.ndarray, w: np.ndarray, B: torch.Tensor) -> np.ndarray:
    """LBS of canonical template vertices with their field weights: (V, 3), (V, J), (J, 4, 4)."""
    T = (torch.from_numpy(w).double() @ B.double().reshape(-1, 16)).reshape(-1, 4, 4)
    x = torch.from_numpy(v_c).double()
    return ((T[:, :3, :3] @ x[:, :, None])[..., 0] + T[:, :3, 3]).numpy()


def save_picture(path: str | os.PathLike, result, posed: list[tuple[str, np.ndarray, np.ndarray,
                                                                   np.ndarray]]) -> None:
    """PNG: the canonical template (front, side) and LBS-posed templates beside their scans."""
    from fite.viz import contact_sheet, render_mesh, save_png
    from fite.viz.camera import parse_views

    front, side = parse_views("front,side")[:2]
    imgs = [render_mesh(result.verts_mesh, result.faces_mesh, front, size=256),
            render_mesh(result.verts_mesh, result.faces_mesh, side, size=256)]
    labels = ["template (front)", "template (side)"]
    for name, pv, sv, sf in posed:
        imgs += [render_mesh(pv, result.faces_mesh, front, size=256),
                 render_mesh(sv, sf, front, size=256)]
        labels += [f"{name} posed", f"{name} scan"]
    save_png(path, contact_sheet(imgs, ncols=4, labels=labels, title="fite template"))
