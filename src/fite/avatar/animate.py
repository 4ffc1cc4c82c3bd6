"""Animation and evaluation of a trained avatar (method §4.7): any pose sequence → posed point clouds.

Inference runs the networks in eval mode (BN running statistics), in batches of frames of one subject.
Outputs are in the scan's frame (translation restored). Poses never seen in training work as long
as they are poses of the subject's body (a BVH is retargeted to it first, ``fite.motion``).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from fite._util.spacing import evenly_spaced
from fite.avatar.io import MESH_FORMATS, write_mesh, write_points_ply
from fite.avatar.methods import AvatarNetworks, MethodSubject
from fite.avatar.model import base_output, prepare_inputs
from fite.avatar.train import TrainFrame
from fite.errors import ConfigError, MeshError

log = logging.getLogger(__name__)

__all__ = ["Prediction", "predict", "animate_sequence", "AnimationFiles", "POINT_FORMATS", "parse_formats",
           "parse_mesh_formats", "evaluate_frames", "frame_jobs", "measure_frame", "measure_frames",
           "collect_metrics", "render_pair", "spaced_frames"]


@dataclass(frozen=True)
class Prediction:
    """Posed point clouds of T frames, scan frame (translation added), metres.

    Attributes:
        x: (T, N, 3) float32 points. n: (T, N, 3) float32 unit normals.
    """

    x: Tensor
    n: Tensor


@torch.no_grad()
def predict(model: AvatarNetworks, g: Tensor, sd: MethodSubject, poses: Tensor, transl: Tensor, *,
            batch_size: int = 4, base: bool = False) -> Prediction:
    """Run the avatar (or the "base" output) for a sequence of poses of one subject.

    Args:
        model: trained networks (switched to eval mode here).
        g: (C, N) the subject's geometric features.
        sd: the subject.
        poses: (T, J, 3) float poses. transl: (T, 3) float translations.
        batch_size: frames per forward.
        base: return the LBS-posed template instead (no corrector, no residual).

    With ``model.cfg.novelty_gate`` the subject's ``novelty`` reference gates the outputs (a subject
    without one runs ungated). With ``model.cfg.output_normals`` ``template`` the normals are the
    base's (the template's, posed by LBS) instead of the normal head's; with ``blend`` their bisector.
    The networks run on the model's device (the inputs are taken there); the prediction is on the CPU.
    """
    if hasattr(model, "predict_poses"):  # a baseline that finds its own posed surfaces (SNARF)
        return Prediction(*model.predict_poses(sd, poses, transl, base=base))
    model.eval()
    dev = next(model.parameters()).device
    sd, g, poses, transl = sd.to(dev), g.to(dev), poses.to(dev), transl.to(dev)
    xs, ns = [], []
    for i in range(0, len(poses), batch_size):
        pose = poses[i:i + batch_size].float()
        if base:
            x, n = base_output(sd, pose)
        else:
            ids = [0] * len(pose)
            posmaps, grid, p, M = prepare_inputs([sd], ids, pose)
            ref = sd.novelty if model.cfg.novelty_gate else None
            out = model(posmaps, grid, g[None].expand(len(pose), *g.shape), p, M, reference=ref)
            x, n = out.x, out.n
            if model.cfg.output_normals == "template":
                n = sd.posed_normals(M)
            elif model.cfg.output_normals == "blend":
                n = torch.nn.functional.normalize(n + sd.posed_normals(M), dim=-1)
        xs.append((x + transl[i:i + batch_size, None].float()).cpu())
        ns.append(n.cpu())
    return Prediction(torch.cat(xs), torch.cat(ns))


def render_pair(pred: np.ndarray, pred_n: np.ndarray, gt: np.ndarray | None, gt_n: np.ndarray | None,
                *, size: int = 256) -> list[np.ndarray]:
    """Front renders of a prediction (and its GT), sharing one framing."""
    from fite.viz import render_points
    from fite.viz.camera import frame_views, parse_views

    view = parse_views("front")[0]
    clouds = [pred] + ([gt] if gt is not None else [])
    framing = frame_views(np.concatenate(clouds), [view], size)
    imgs = [render_points(pred, pred_n, view=view, size=size, framing=framing)]
    if gt is not None:
        imgs.append(render_points(gt, gt_n, view=view, size=size, framing=framing))
    return imgs


POINT_FORMATS = ("ply", "npz")
"""Point-cloud outputs of :func:`animate_sequence`: a PLY per frame, or one npz of the whole sequence."""

ANIMATION_NPZ = "animation.npz"


@dataclass(frozen=True)
class AnimationFiles:
    """What :func:`animate_sequence` wrote; the outputs not asked for are empty or None.

    Attributes:
        num_frames: F, the frames animated.
        points: F per-frame PLY point clouds ``frame-00000.ply`` (format ``ply``).
        npz: the sequence's ``animation.npz`` (format ``npz``).
        meshes: per-frame Poisson meshes ``frame-00000_poisson.<ply|obj|glb>``, frame by frame.
        gif: ``animation.gif``.
    """

    num_frames: int
    points: list[Path]
    npz: Path | None
    meshes: list[Path]
    gif: Path | None


def parse_formats(value: str | Sequence[str], allowed: Sequence[str], *, flag: str) -> tuple[str, ...]:
    """The formats of ``"ply,npz"`` (or a sequence of names), each once, in the given order; a name not
    in ``allowed``, or none at all, is a one-line ConfigError naming ``flag``."""
    names = value.split(",") if isinstance(value, str) else [str(n) for n in value]
    out = tuple(dict.fromkeys(n.strip().lower() for n in names if n.strip()))
    if not out or any(n not in allowed for n in out):
        given = value if isinstance(value, str) else ",".join(names)
        raise ConfigError(f"{flag} {given!r}: expected one of {', '.join(allowed)}, or several separated by "
                          f"commas ({','.join(allowed[:2])})")
    return out


def parse_mesh_formats(meshes: str | Sequence[str] | bool | None) -> tuple[str, ...]:
    """``meshes`` as file types: True is ``ply`` (the flag's old meaning); False, None or an empty
    sequence none (an empty string is an error: ``--meshes ''``)."""
    if isinstance(meshes, bool) or meshes is None:
        return ("ply",) if meshes else ()
    if not isinstance(meshes, str) and len(meshes) == 0:
        return ()
    return parse_formats(meshes, MESH_FORMATS, flag="--meshes")


def animate_sequence(model: AvatarNetworks, g: Tensor, sd: MethodSubject, poses: Tensor, transl: Tensor,
                     out_dir: str | Path, *, formats: str | Sequence[str] = ("ply",),
                     meshes: str | Sequence[str] | bool | None = None, gif: bool = True, fps: float = 10.0,
                     motion_fps: float | None = None, frame_ids: Sequence[int] | np.ndarray | None = None,
                     batch_size: int = 4, progress: bool = False) -> AnimationFiles:
    """Pose the avatar by each pose and write its point clouds (translation restored), optional
    Poisson meshes and a GIF; the CLI's ``fite animate`` and Python callers share this.

    Args:
        model, g, sd: the trained avatar, the subject's features (C, N), the subject.
        poses: (F, J, 3) poses of ``sd.body``. transl: (F, 3).
        out_dir: output folder.
        formats: ``ply`` (``frame-00000.ply`` per frame, points + normals), ``npz`` (one
            ``animation.npz``: ``points`` and ``normals`` (F, N, 3) float32, ``poses`` (F, J, 3),
            ``transl`` (F, 3), ``fps``, ``frames`` (F,) int64 and ``subject``), or both.
        meshes: also write screened-Poisson meshes ``frame-00000_poisson.<ply|obj|glb>`` in these
            formats (``"obj"``, ``"ply,glb"``; True: ``ply``); each frame is meshed once.
        gif: write ``animation.gif`` (front view, one framing for the whole sequence).
        fps: GIF frame rate.
        motion_fps: the motion's frame rate the npz records (default ``fps``).
        frame_ids: (F,) index of each pose in its motion, for the npz (default 0..F-1).

    Returns:
        the written files.

    Raises:
        ConfigError: an unknown format. MeshError: a frame whose Poisson mesh fails.
    """
    from tqdm import tqdm

    from fite._util.io import save_npz

    kinds = parse_formats(formats, POINT_FORMATS, flag="--format")
    mesh_fmts = parse_mesh_formats(meshes)
    frame_ids = np.arange(len(poses)) if frame_ids is None else np.asarray(frame_ids, dtype=np.int64)
    if frame_ids.shape != (len(poses),):
        raise ValueError(f"animate_sequence: frame_ids {frame_ids.shape} for {len(poses)} poses; expected (F,)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths, mesh_paths, frames = [], [], []
    pred_all = predict(model, g, sd, poses, transl, batch_size=batch_size)
    x_all, n_all = pred_all.x.numpy(), pred_all.n.numpy()
    npz = None
    if "npz" in kinds:
        npz = out_dir / ANIMATION_NPZ
        save_npz(npz, {"points": x_all, "normals": n_all, "poses": poses.float().cpu().numpy(),
                       "transl": transl.float().cpu().numpy(), "fps": np.float64(motion_fps or fps),
                       "frames": frame_ids, "subject": np.array(sd.name)}, compress=False)
    framing = None
    if gif:
        from fite.viz import render_points
        from fite.viz.camera import frame_views, parse_views

        view = parse_views("front")[0]
        framing = frame_views(x_all[:, ::10].reshape(-1, 3), [view], 256)
    for t in tqdm(range(len(x_all)), disable=not progress, desc="fite animate", unit="frame"):
        if "ply" in kinds:
            path = out_dir / f"frame-{t:05d}.ply"
            write_points_ply(path, x_all[t], n_all[t])
            paths.append(path)
        if mesh_fmts:
            from fite.geometry.poisson import poisson_mesh

            v, f = poisson_mesh(x_all[t], n_all[t])
            for fmt in mesh_fmts:
                mesh_paths.append(out_dir / f"frame-{t:05d}_poisson.{fmt}")
                write_mesh(mesh_paths[-1], v, f, file_type=fmt)
        if gif:
            frames.append(render_points(x_all[t], n_all[t], view=view, size=256, framing=framing))
    gif_path = None
    if gif and frames:
        from fite.viz import save_gif

        gif_path = out_dir / "animation.gif"
        save_gif(gif_path, frames, fps)
    return AnimationFiles(len(x_all), paths, npz, mesh_paths, gif_path)


def spaced_frames(frames: Sequence[TrainFrame], max_frames: int | None) -> list[TrainFrame]:
    """At most ``max_frames`` frames evenly spaced over the sequence (first and last kept); all if None."""
    return evenly_spaced(frames, max_frames or None)


def frame_jobs(model: AvatarNetworks, g: Tensor, sd: MethodSubject, frames: Sequence[TrainFrame], *,
               minimal_body: bool = False, key: str = "",
               others: dict[str, tuple[AvatarNetworks, Tensor, MethodSubject]] | None = None,
               base: str | None = None) -> list[dict]:
    """The arrays :func:`measure_frame` needs per frame: ground truth, the points with normals (world
    frame) of every avatar measured (``job["methods"]``, by key), one base output, and the LBS-posed
    naked body when ``minimal_body``. The networks run here, so the measuring can go to worker
    processes that need no model.

    Args:
        model, g, sd: the avatar measured under ``key`` ("" gives today's ``chamfer``/``cos``).
        frames: the frames; every avatar is posed by the same poses.
        others: further avatars by key (other runs of the same subject), measured on the same frames
            against the same ground-truth mesh.
        base: key of the avatar whose base output is measured (default ``key``).
    """
    frames = list(frames)
    if not frames:
        return []
    avatars = {key: (model, g, sd), **(others or {})}
    if {"base", "minimal"} & set(avatars):
        raise ConfigError(f"avatar keys {sorted(avatars)}: 'base' and 'minimal' name the reference rows")
    poses = torch.stack([f.pose for f in frames])
    transl = torch.stack([f.transl for f in frames])
    preds = {k: predict(m, gk, sdk, poses, transl) for k, (m, gk, sdk) in avatars.items()}
    based = avatars[key if base is None else base]
    base_pred = predict(*based, poses, transl, base=True)
    faces = sd.body.faces.cpu().numpy()
    jobs = []
    for t, fr in enumerate(frames):
        job = {"subject": sd.name, "frame": fr.name,
               "gt": ((fr.points + fr.transl).numpy(), fr.normals.numpy()),
               "methods": {k: (p.x[t].numpy(), p.n[t].numpy()) for k, p in preds.items()},
               "base": (base_pred.x[t].numpy(), base_pred.n[t].numpy())}
        if minimal_body:
            with torch.no_grad():
                v = (sd.body.posed_vertices(fr.pose.double()) + fr.transl.double()).cpu().numpy()
            job["minimal"] = (v, faces)
        jobs.append(job)
    return jobs


def measure_frame(job: dict, *, num_samples: int = 200_000, seed: int = 0, poisson=None,
                  cache: str | None = None) -> dict | None:
    """Paper-protocol metrics of one :func:`frame_jobs` entry: the ground truth's Poisson mesh is built
    once and shared by every avatar, the base and the naked body's mesh; each avatar and the base are
    Poisson-meshed, then Chamfer and S_cos of each (``chamfer_<key>``, ``cos_<key>``; the base's and
    the body's end in ``_base`` and ``_minimal``). None when a mesh fails (logged), for every method
    alike, so all rows of a table measure the same frames: e.g. an untrained avatar whose Poisson mesh
    is not watertight. With ``cache`` (a folder, :class:`fite.eval.MeasureCache`) a measurement of the
    same arrays and settings is read instead of made, and the ground truth is meshed only when one is
    missing."""
    from fite.eval import MeasureCache, measure_key, paper_metrics
    from fite.geometry.poisson import PoissonSettings, closed_poisson_mesh

    poisson = poisson or PoissonSettings()
    kw = {"num_samples": num_samples, "rng": seed}
    inputs = {**{k: ("points", xn) for k, xn in job["methods"].items()}, "base": ("points", job["base"])}
    if "minimal" in job:
        inputs["minimal"] = ("mesh", job["minimal"])
    store = MeasureCache(cache) if cache is not None else None
    settings = {"poisson": dataclasses.asdict(poisson), **kw}
    keys, values = {}, {}
    if store is not None:
        keys = {k: measure_key(kind, job["gt"], arrays, settings) for k, (kind, arrays) in inputs.items()}
        values = {k: store.get(key) for k, key in keys.items()}
    missing = [k for k in inputs if values.get(k) is None]
    try:
        if missing:
            gt = closed_poisson_mesh(*job["gt"], poisson)
        for k in missing:
            kind, arrays = inputs[k]
            mesh = closed_poisson_mesh(*arrays, poisson) if kind == "points" else arrays
            m = paper_metrics(*gt, *mesh, **kw)
            values[k] = (m.chamfer, m.cos_sim)
            if store is not None:
                store.put(keys[k], m.chamfer, m.cos_sim)
    except MeshError as e:
        log.warning("%s: frame %s not evaluated (%s)", job["subject"], job["frame"], e)
        return None
    out: dict = {"frame": job["frame"]}
    for k in inputs:
        sfx = f"_{k}" if k else ""
        out.update({f"chamfer{sfx}": values[k][0], f"cos{sfx}": values[k][1]})
    return out


def measure_frames(jobs: list[dict], *, workers: int = 1, on_result: Callable[[], None] | None = None,
                   **kw) -> list[dict | None]:
    """:func:`measure_frame` of every job, in order; ``workers`` > 1 measures in that many processes
    (the Poisson solves are single-threaded, so frames run side by side; the numbers do not depend
    on ``workers``). ``on_result`` is called after each frame (progress)."""
    done = on_result or (lambda: None)
    if workers <= 1 or len(jobs) <= 1:
        out = []
        for job in jobs:
            out.append(measure_frame(job, **kw))
            done()
        return out
    import multiprocessing
    import os
    from concurrent.futures import ProcessPoolExecutor

    from fite._util.workers import die_with_parent

    ctx = multiprocessing.get_context("spawn")  # fork after torch/OpenMP start can deadlock
    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=ctx, initializer=die_with_parent,
                             initargs=(os.getpid(),)) as pool:
        futures = [pool.submit(measure_frame, job, **kw) for job in jobs]
        out = []
        for fut in futures:
            out.append(fut.result())
            done()
    return out


def evaluate_frames(model: AvatarNetworks, g: Tensor, sd: MethodSubject, frames: list[TrainFrame], *,
                    num_samples: int = 200_000, max_frames: int | None = None, seed: int = 0,
                    poisson=None, minimal_body: bool = False, workers: int = 1) -> dict:
    """Paper-protocol Chamfer (Poisson meshes, bbox-normalised, method §5) of avatar and base.

    The ground truth's Poisson mesh is built once per frame and shared by every method measured.

    Args:
        frames: the subject's test frames (points with translation removed; it is re-added).
        max_frames: evaluate only the first frames (evenly spaced) when set.
        poisson: PoissonSettings of every mesh (None: the default).
        minimal_body: also measure the naked body posed by LBS (``chamfer_minimal``, ``cos_minimal``).
        workers: processes that measure frames side by side (:func:`measure_frames`).

    Returns:
        dict with per-frame lists ``chamfer``, ``chamfer_base``, ``cos``, ``cos_base`` (and the minimal
        body's) and their means.
    """
    jobs = frame_jobs(model, g, sd, spaced_frames(frames, max_frames), minimal_body=minimal_body)
    measured = measure_frames(jobs, workers=workers, num_samples=num_samples, seed=seed, poisson=poisson)
    return collect_metrics(measured, minimal_body=minimal_body)


def collect_metrics(measured: Sequence[dict | None], *, minimal_body: bool = False,
                    methods: Sequence[str] = ("",)) -> dict:
    """Per-frame lists and means of :func:`measure_frame` results (failed frames, None, left out), of
    the avatars ``methods`` (keys of :func:`frame_jobs`), the base and, with ``minimal_body``, the body."""
    sfx = [f"_{k}" if k else "" for k in (*methods, "base")]
    keys = [f"{metric}{x}" for metric in ("chamfer", "cos") for x in sfx]
    keys += ["chamfer_minimal", "cos_minimal"] if minimal_body else []
    ok = [r for r in measured if r is not None]
    res: dict[str, list] = {"frames": [r["frame"] for r in ok], **{k: [r[k] for r in ok] for k in keys}}
    for k in keys:
        res[f"mean_{k}"] = float(np.mean(res[k])) if res[k] else float("nan")
    return res
