"""PNG pictures of bodies, motions, PLY/OBJ meshes and point clouds

``fite render``: contact sheets (PNG) and animations (GIF) of bodies, motions, meshes and point clouds.

One body.npz renders its rest, T- and canonical poses, or with ``--motion`` the selected frames of a
pose sequence (one row per view, one framing for all frames). Other inputs (PLY/OBJ/... meshes,
PLY point clouds, scan npz files, further bodies) are drawn side by side, one row per view.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fite.errors import ConfigError, DataError, FiteError, MeshError

if TYPE_CHECKING:  # the rendering stack (torch, numba) loads in run(), not for --help
    from fite.body.skinned_body import SkinnedBody
    from fite.viz.camera import View

log = logging.getLogger(__name__)

POSE_CHUNK = 16  # frames posed per LBS call
DEFAULT_SHEET_FRAMES = 8  # frames on a sheet when --frames is not given
TURNTABLE_STEPS = 24
TURNTABLE_FPS = 12.0


@dataclass(frozen=True)
class Item:
    """One thing to draw: a mesh (faces given) or a point cloud (faces None), world frame."""

    label: str
    vertices: np.ndarray
    faces: np.ndarray | None = None
    normals: np.ndarray | None = None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", type=Path,
                   help="a body.npz, or meshes / point clouds (.ply .obj .off .stl .glb, scan .npz)")
    p.add_argument("--out", type=Path, required=True, help="output PNG contact sheet")
    p.add_argument("--motion", type=Path, help="a motion .npz made for the body (`fite motion`)")
    p.add_argument("--frames", help="motion frames: start:stop:step, a comma list or one index "
                   f"(default {DEFAULT_SHEET_FRAMES} evenly spaced frames)")
    p.add_argument("--views", default="front",
                   help="comma-separated views: front, side, left, right, back, three_quarter, top "
                   "or an azimuth in degrees (default front)")
    p.add_argument("--size", type=int, default=256, help="tile size in pixels (default 256)")
    p.add_argument("--supersample", type=int, default=2, help="anti-aliasing factor (default 2)")
    p.add_argument("--flat", action="store_true", help="flat shading instead of smooth normals")
    p.add_argument("--point-radius", type=float, default=None, help="point splat radius, pixels")
    p.add_argument("--own-framing", action="store_true",
                   help="frame each input on its own (default: one scale and centre for all)")
    p.add_argument("--gif", type=Path, help="also write an animation (motion) or a turntable")
    p.add_argument("--fps", type=float, default=None, help="GIF frame rate")


def parse_frames(spec: str | None, num_frames: int, *, where: str = "--frames") -> np.ndarray:
    """``"0:100:10"``, ``"3,7,9"`` or ``"5"`` → int64 frame indices, each in [0, num_frames).

    Raises:
        ConfigError: malformed text, an index out of range, or an empty selection.
    """
    if spec is None:
        return np.unique(np.linspace(0, num_frames - 1, min(num_frames, DEFAULT_SHEET_FRAMES)).round()
                         ).astype(np.int64)
    try:
        if ":" in spec:
            parts = [int(t) if t.strip() else None for t in spec.split(":")]
            if len(parts) > 3:
                raise ValueError(spec)
            start, stop, step = (parts + [None] * 3)[:3]
            start = 0 if start is None else start
            stop = num_frames if stop is None else stop
            step = 1 if step is None else step
            ok = step > 0 and 0 <= start < num_frames and stop <= num_frames
            idx = np.arange(start, stop, step, dtype=np.int64) if ok else np.zeros(0, np.int64)
        else:
            idx = np.array([int(t) for t in spec.split(",") if t.strip()], dtype=np.int64)
    except ValueError:
        raise ConfigError(f"{where} {spec!r}: expected start:stop:step, a comma list or an index") from None
    if len(idx) == 0 or idx.min() < 0 or idx.max() >= num_frames:
        raise ConfigError(f"{where} {spec!r}: selects no frames or frames outside [0, {num_frames}) "
                          "of the motion")
    return idx


def _is_body_npz(path: Path) -> bool:
    from fite._util.io import load_npz

    return path.suffix == ".npz" and "weights" in load_npz(path)


def load_item(path: Path) -> Item:
    """A mesh or point cloud from a file (trimesh, ``process=False``), a scan npz or a body.npz."""
    from fite._util.io import load_npz
    from fite.body.skinned_body import SkinnedBody

    if not path.is_file():
        raise DataError(f"{path}: file not found")
    if path.suffix == ".npz":
        z = load_npz(path)
        if "weights" in z:
            body = SkinnedBody.load(path)
            return Item(path.name, body.vertices.numpy(), body.faces.numpy())
        if "scan_v" in z and "scan_f" in z:
            return Item(path.name, np.asarray(z["scan_v"], np.float64), np.asarray(z["scan_f"], np.int64))
        if "scan_pc" in z:
            n = np.asarray(z["scan_n"], np.float64) if "scan_n" in z else None
            return Item(path.name, np.asarray(z["scan_pc"], np.float64), None, n)
        raise DataError(f"{path}: has none of the fields weights, scan_v+scan_f, scan_pc; "
                        "expected a body.npz or a scan npz")
    import trimesh

    try:
        geom = trimesh.load(path, process=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise MeshError(f"{path}: cannot read as a mesh or point cloud ({type(e).__name__}: {e})") from e
    if isinstance(geom, trimesh.Scene):
        parts = list(geom.geometry.values())
        if not parts:
            raise MeshError(f"{path}: holds no geometry")
        geom = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
    v = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or not np.isfinite(v).all():
        raise MeshError(f"{path}: field 'vertices' has shape {v.shape}; expected (N>0, 3) finite")
    f = np.asarray(getattr(geom, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    if len(f):
        return Item(path.name, v, f)
    data = geom.metadata.get("_ply_raw", {}).get("vertex", {}).get("data", {})
    # trimesh keeps a PLY's vertex properties as a dict (ASCII files) or a structured array (binary)
    names = set(data) if isinstance(data, dict) else set(getattr(getattr(data, "dtype", None), "names", None) or ())
    n = None
    if {"nx", "ny", "nz"} <= names:
        n = np.stack([np.asarray(data[k], np.float64).reshape(-1) for k in ("nx", "ny", "nz")], 1)
    return Item(path.name, v, None, n if n is not None and n.shape == v.shape else None)


def _draw(item: Item, view: View, framing, args: argparse.Namespace) -> np.ndarray:
    from fite.viz.render import render_mesh, render_points

    if item.faces is not None:
        return render_mesh(item.vertices, item.faces, view, size=args.size, framing=framing,
                           smooth=not args.flat, supersample=args.supersample)
    return render_points(item.vertices, item.normals, view=view, size=args.size, framing=framing,
                         radius=args.point_radius, supersample=args.supersample)


def _sheet(items: list[Item], views: list[View], args, title: str, progress: bool) -> np.ndarray:
    """One row per view, one column per item, one framing for all (or one per item)."""
    from tqdm import tqdm

    from fite.viz.camera import frame_views
    from fite.viz.image import contact_sheet

    shared = frame_views([it.vertices for it in items], views, args.size)
    own = [frame_views(it.vertices, views, args.size) for it in items] if args.own_framing else None
    tiles, labels = [], []
    bar = tqdm(total=len(items) * len(views), desc="render", unit="img",
               disable=not progress or len(items) * len(views) < 8)
    for view in views:
        for k, it in enumerate(items):
            tiles.append(_draw(it, view, own[k] if own else shared, args))
            labels.append(f"{it.label}, {view.name}")
            bar.update()
    bar.close()
    return contact_sheet(tiles, ncols=len(items), labels=labels, title=title)


def _turntable(items: list[Item], args) -> tuple[list[np.ndarray], float]:
    from tqdm import tqdm

    from fite.viz.camera import View, frame_views
    from fite.viz.image import contact_sheet

    views = [View(360.0 * s / TURNTABLE_STEPS, 0.0, 0.0, "") for s in range(TURNTABLE_STEPS)]
    framing = frame_views([it.vertices for it in items], views, args.size)
    frames = [contact_sheet([_draw(it, v, framing, args) for it in items], ncols=len(items))
              for v in tqdm(views, desc="turntable", unit="frame", disable=args.no_progress)]
    return frames, TURNTABLE_FPS


def _body_items(body: SkinnedBody) -> list[Item]:
    import torch

    faces = body.faces.numpy()
    poses = [("rest", body.zero_pose())]
    if float(body.tpose.abs().max()) > 0:
        poses.append(("T-pose", body.tpose))
    try:
        poses.append(("canonical", body.canonical_pose()))
    except FiteError as e:
        log.warning("no canonical pose tile: %s", e)
    v = body.posed_vertices(torch.stack([p for _, p in poses]))  # (B, V, 3)
    return [Item(name, v[i].numpy(), faces) for i, (name, _) in enumerate(poses)]


def _motion_items(body: SkinnedBody, path: Path, spec: str | None, progress: bool) -> tuple[list[Item], float, str]:
    import torch
    from tqdm import tqdm

    from fite.motion.sequence import MotionSequence

    seq = MotionSequence.load(path, body=body)
    idx = parse_frames(spec, seq.num_frames, where=f"--frames for {path}")
    faces = body.faces.numpy()
    items = []
    with torch.no_grad():
        for s in tqdm(range(0, len(idx), POSE_CHUNK), desc="pose", unit="chunk",
                      disable=not progress or len(idx) <= POSE_CHUNK):
            sel = torch.from_numpy(idx[s: s + POSE_CHUNK])
            v = body.posed_vertices(seq.poses[sel], seq.transl[sel]).numpy()  # (B, V, 3)
            items += [Item(f"frame {int(i)}", v[k], faces) for k, i in enumerate(sel.tolist())]
    step = int(np.median(np.diff(idx))) if len(idx) > 1 else 1
    return items, seq.fps / max(step, 1), seq.name or path.stem


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from fite.body.skinned_body import SkinnedBody
    from fite.viz.camera import frame_views, parse_views
    from fite.viz.image import contact_sheet, save_gif, save_png

    progress = not getattr(args, "no_progress", False)
    args.no_progress = not progress
    if args.size < 8 or args.supersample < 1:
        raise ConfigError(f"--size {args.size} / --supersample {args.supersample}: expected ≥ 8 and ≥ 1")
    views = parse_views(args.views)
    for p in args.inputs:
        if not p.is_file():
            raise DataError(f"{p}: file not found")
    single_body = len(args.inputs) == 1 and _is_body_npz(args.inputs[0])
    if args.motion is not None and not single_body:
        raise ConfigError("--motion needs exactly one input, a body.npz")
    gif_fps = args.fps
    if single_body:
        body = SkinnedBody.load(args.inputs[0])
        if args.motion is not None:
            items, fps, name = _motion_items(body, args.motion, args.frames, progress)
            title = f"{name}: {len(items)} frames of {args.inputs[0].name}"
            gif_fps = gif_fps or fps
        else:
            items, title = _body_items(body), f"{args.inputs[0].name}: {body.num_vertices} vertices"
    else:
        items = [load_item(p) for p in args.inputs]
        title = ", ".join(it.label for it in items)
    save_png(args.out, _sheet(items, views, args, title, progress))
    log.info("wrote %s (%d items x %d views)", args.out, len(items), len(views))
    if args.gif is not None:
        if args.motion is not None:
            framing = frame_views([it.vertices for it in items], views, args.size)
            frames = [contact_sheet([_draw(it, v, framing, args) for v in views], ncols=len(views),
                                    labels=[it.label] + [""] * (len(views) - 1))
                      for it in tqdm(items, desc="gif", unit="frame", disable=not progress)]
        else:
            frames, fps = _turntable(items, args)
            gif_fps = gif_fps or fps
        save_gif(args.gif, frames, gif_fps)
        log.info("wrote %s (%d frames at %.3g fps)", args.gif, len(frames), gif_fps)
    return 0
