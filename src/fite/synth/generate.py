"""The synthetic clothed-scan generator (`fite synth`): body, motion, splits, scans.

:func:`generate_subject` writes a subject folder: ``body.npz`` (Anny of the given phenotype),
``train/`` and ``test/`` frames (pose, transl and a closed scan from :mod:`.scanner` for every frame),
``fite/gt_canonical.npz`` (the outfit evaluated at ``body.canonical_pose(15)``, no translation,
scanned and closed the same way, plus the raw posed garments), ``subject.json`` (every setting and the
split) and ``preview.png`` (front and side views of a few scans). Splits: ``interpolation`` takes
every ``every``-th of the chosen frames for training and the others for testing (as the paper does
for ReSynth), and with a ``test_motion`` adds ``extrapolation/`` frames of it; ``extrapolation`` trains
on the motion and tests on ``test_motion`` (in ``test/``). ``frames=N`` takes N
frames evenly spread over the whole motion (first and last included). Frames run in ``workers``
spawned processes (each builds the body and outfit once), are written atomically and are skipped
when already present (``fresh`` deletes them first). Each worker also measures the frame
(:func:`frame_quality`): garment penetration into the posed body, scan points inside it (hands
apart) and, for hanging garments, whether the space between the legs is inside the scan.
``calibration=N`` adds N training frames, ``train/calibration_00.npz`` …, in the procedural ``a-pose``
(arms 45° down, legs spread as in the canonical pose; each scanned with its own seed), as a scan
session opens with the subject holding a calibration pose: the template
stage extracts at the least-posed training frame (method §3.8), and a frame near the canonical pose
is what tells it how loose cloth hangs there, which no walking frame shows.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import igl
import numpy as np
import torch

from fite import __version__
from fite._util.io import atomic_write, load_npz, save_npz
from fite._util.owned import owned_folder
from fite._util.spacing import evenly_spaced
from fite._util.workers import die_with_parent
from fite.data.frame import ScanFrame, write_frame
from fite.data.subject import SPLITS, Subject
from fite.errors import ConfigError, MeshError
from fite.motion.resolve import resolve_motion
from fite.synth.deform import DeformOptions, pose_body_visible, pose_outfit
from fite.synth.scanner import ScannerSettings, scan_frame

log = logging.getLogger(__name__)

__all__ = ["SynthReport", "generate_subject", "resolve_motion", "pick_frames", "frame_quality"]

STAGES = ("posing", "ray_casting", "poisson", "sampling", "writing")
HAND_JOINTS = ("left_wrist", "right_wrist", "left_hand", "right_hand")
INSIDE_M = -0.002  # scan points more than 2 mm inside the posed body
PENETRATION_M = -0.001  # garment vertices more than 1 mm inside the posed body
GAP_SAMPLES = 9  # points on each leg-gap segment (inner 80% of it)
HEM_MARGIN_M = 0.03  # a leg-gap segment is measured when the rest hem hangs this far below its height
PREVIEW_FRAMES = 6
SUBJECT_KIND = "synth subject"
CANONICAL_EXTRA_SETTLE_S = 1.0  # the simulated canonical ground truth holds the pose this much longer


@dataclass(frozen=True)
class SynthReport:
    """What :func:`generate_subject` did.

    Attributes:
        out_dir: the subject folder.
        written: frames written per split in this run.
        skipped: frames already present (resume).
        timings: seconds summed over the frames of this run, per stage (see STAGES).
        quality: per-frame measurements (see :func:`frame_quality`), keyed by ``split/name``.
        wall_s: wall time of the whole run.
        failed: ``split/name`` → error of the frames whose scan could not be closed (not written).
    """

    out_dir: Path
    written: dict[str, int]
    skipped: int
    timings: dict[str, float]
    quality: dict[str, dict]
    wall_s: float
    failed: dict[str, str] = dataclasses.field(default_factory=dict)

    def summary_lines(self) -> list[str]:
        n = max(1, sum(self.written.values()))
        split = ", ".join(f"{k} {v / n:.2f}" for k, v in self.timings.items())
        q = list(self.quality.values())
        lines = [f"subject  {self.out_dir}",
                 "frames   " + ", ".join(f"{k} {v}" for k, v in self.written.items())
                 + f" written, {self.skipped} skipped",
                 f"time     {self.wall_s:.1f} s wall; per frame (s): {split}"]
        if q:
            worst = min(x["garment_ok_frac"] for x in q)
            lines.append(f"quality  garment vertices ≥ −1 mm: worst frame {100 * worst:.2f}%, max penetration "
                         f"{1e3 * max(0.0, -min(x['garment_min_sd_m'] for x in q)):.1f} mm; scan points > 2 mm inside "
                         f"the body: worst {100 * max(x['inside_frac'] for x in q):.2f}% "
                         f"(hands {100 * max(x['inside_frac_hands'] for x in q):.2f}%)")
            parts = []
            for seg in ("knees", "thighs"):
                gaps = [x[f"gap_inside_frac_{seg}"] for x in q if f"gap_inside_frac_{seg}" in x]
                if gaps:
                    full = sum(g == 1.0 for g in gaps)
                    parts.append(f"{seg}: all inside in {full}/{len(gaps)} frames, worst {100 * min(gaps):.1f}%")
            if parts:
                lines.append("legs     gap points inside the scan: " + "; ".join(parts))
        lines += [f"failed   {k}: {v}" for k, v in self.failed.items()]
        return lines


# ----------------------------------------------------------------------------------------- inputs
def pick_frames(num_frames: int, count: int | None) -> np.ndarray:
    """(n,) int64 frame indices: ``count`` spread evenly over the sequence (ends included), or all."""
    if count is not None and count < 1:
        raise ConfigError(f"--frames {count}: expected a positive count")
    if count is None or count >= num_frames:
        return np.arange(num_frames, dtype=np.int64)
    return np.unique(np.round(np.linspace(0, num_frames - 1, count)).astype(np.int64))


def _jobs(seq, test_seq, split: str, every: int, frames, test_frames,
          test_keep: int | None = None) -> list[tuple[str, str, int, bool | str]]:
    """(split, name, source index, source) per frame; the source is False (the motion), True (the
    test motion) or, for the frame :func:`generate_subject` adds, ``"calibration"``. ``test_keep``
    scans only that many of each test set's frames (:func:`fite._util.spacing.evenly_spaced`), the training frames stay."""
    if test_keep is not None and test_keep < 1:
        raise ConfigError(f"--test-keep {test_keep}: expected a positive count")
    idx = pick_frames(seq.num_frames, frames)
    if split == "interpolation":
        if every < 2:
            raise ConfigError(f"--every {every}: expected an integer ≥ 2 (1 would leave no test frame)")
        marked = [("train" if i % every == 0 else "test", f"{s:05d}", int(s), False) for i, s in enumerate(idx)]
        tests = evenly_spaced([j for j in marked if j[0] == "test"], test_keep)
        jobs = [j for j in marked if j[0] == "train" or j in tests]
        if test_seq is not None:  # a second test set on another motion
            jobs += evenly_spaced([("extrapolation", f"{s:05d}", int(s), True)
                                 for s in pick_frames(test_seq.num_frames, test_frames or frames)], test_keep)
        return jobs
    if split != "extrapolation":
        raise ConfigError(f"--split {split!r}: expected interpolation or extrapolation")
    if test_seq is None:
        raise ConfigError("--split extrapolation needs --test-motion (a .bvh, .npz or procedural name)")
    test_idx = pick_frames(test_seq.num_frames, test_frames or frames)
    return ([("train", f"{s:05d}", int(s), False) for s in idx]
            + evenly_spaced([("test", f"{s:05d}", int(s), True) for s in test_idx], test_keep))


# ----------------------------------------------------------------------------------------- workers
@functools.lru_cache(maxsize=2)  # per worker process: build the body and the outfit once
def _scene(phenotype_json: str, outfit_spec: str):
    from fite.body.anny import build_anny
    from fite.synth.garments import make_outfit

    build = build_anny(**json.loads(phenotype_json))
    return build, make_outfit(outfit_spec, build)


def gap_segments(body, outfit) -> tuple[str, ...]:
    """The leg-gap segments a hanging outfit must fill: ``knees`` and/or ``thighs`` (mid-thigh height),
    each when the outfit's rest hem (lowest hanging vertex) lies ``HEM_MARGIN_M`` below it; ``()`` for
    outfits that do not hang. A short skirt (hem above the knees) is not expected to close the knees."""
    hanging = [g.vertices[g.hang > 0, 1] for g in outfit.garments if float(g.hang.max()) > 0]
    if not hanging:
        return ()
    hem_y = min(float(y.min()) for y in hanging)
    J = body.joints.detach().cpu().numpy()
    knee_y = float(J[[body.joint_index("left_knee"), body.joint_index("right_knee")], 1].mean())
    hip_y = float(J[[body.joint_index("left_hip"), body.joint_index("right_hip")], 1].mean())
    heights = {"knees": knee_y, "thighs": 0.5 * (knee_y + hip_y)}
    return tuple(k for k, y in heights.items() if hem_y <= y - HEM_MARGIN_M)


def frame_quality(body, pose, transl, garments, body_full: tuple, result, *,
                  segments: tuple[str, ...] = ()) -> dict:
    """Quality measurements of one frame.

    Args:
        body: the SkinnedBody; pose (J, 3), transl (3,) float64 arrays.
        garments: posed ``(v, faces)`` per garment; body_full: the whole posed body ``(v, faces)``.
        result: the frame's ScanResult.
        segments: the leg-gap segments to measure (:func:`gap_segments`).

    Returns:
        ``garment_ok_frac`` (garment vertices at signed distance ≥ −1 mm), ``garment_min_sd_m``,
        ``inside_frac``/``inside_frac_hands`` (scan points > 2 mm inside the body, away from / at the
        hands: closest body vertex dominated by a wrist or hand joint) and ``gap_inside_frac``
        (points of the measured segments inside the scan: between the knee joints and between the
        mid-thighs), also per segment as ``gap_inside_frac_knees`` / ``_thighs``.
    """
    bv, bf = body_full
    sign = igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER
    gv = np.concatenate([v for v, _ in garments])
    sd_g = igl.signed_distance(gv, bv, bf, sign)[0]
    pc = result.scan_pc.astype(np.float64)
    sd_s, face, _, _ = igl.signed_distance(pc, bv, bf, sign)
    hand_ids = [body.joint_index(n) for n in HAND_JOINTS if n in body.joint_names]
    dominant = body.weights.detach().cpu().numpy().argmax(1)  # (V,)
    hands = np.isin(dominant[bf[face, 0]], hand_ids)
    inside = sd_s < INSIDE_M
    q = {"garment_ok_frac": float((sd_g >= PENETRATION_M).mean()), "garment_min_sd_m": float(sd_g.min()),
         "inside_frac": float(inside[~hands].mean()) if (~hands).any() else 0.0,
         "inside_frac_hands": float(inside[hands].mean()) if hands.any() else 0.0}
    if segments:
        J = body.kinematics(torch.as_tensor(pose), torch.as_tensor(transl)).joints[0].detach().cpu().numpy()
        at = {n: J[body.joint_index(n)] for n in ("left_hip", "right_hip", "left_knee", "right_knee")}
        t = np.linspace(0.1, 0.9, GAP_SAMPLES)[:, None]
        ends = {"knees": (at["left_knee"], at["right_knee"]),
                "thighs": tuple(0.5 * (at[f"{s}_hip"] + at[f"{s}_knee"]) for s in ("left", "right"))}
        inside = []
        for name in segments:
            a, b = ends[name]
            w = igl.fast_winding_number(result.scan_v, result.scan_f, a + t * (b - a))
            q[f"gap_inside_frac_{name}"] = float((w > 0.5).mean())
            inside.append(w > 0.5)
        q["gap_inside_frac"] = float(np.concatenate(inside).mean())
    return q


def _run_job(job: dict) -> dict:
    """Pose, scan, write one frame (or the canonical ground truth); runs in a worker process."""
    if multiprocessing.parent_process() is not None:  # a worker of ours: one thread, the pool parallelises
        torch.set_num_threads(1)
    t0 = time.perf_counter()
    build, outfit = _scene(job["phenotype"], job["outfit"])
    body = build.body
    pose, transl = job["pose"], job["transl"]
    simulated = job.get("garments_v") or [None] * len(outfit.garments)  # fite.synth.physics
    rest = [g for g, v in zip(outfit.garments, simulated, strict=True) if v is None]
    posed = iter(pose_outfit(dataclasses.replace(outfit, garments=tuple(rest)), body, pose, transl, job["deform"])
                 if rest else [])
    garments = [(v.astype(np.float64), g.faces) if v is not None else next(posed)
                for v, g in zip(simulated, outfit.garments, strict=True)]
    visible = pose_body_visible(outfit, body, pose, transl)
    full = (visible[0], body.faces.detach().cpu().numpy().astype(np.int64))
    skin = full if job.get("body_surface", "full") == "full" else visible
    t1 = time.perf_counter()
    rng = np.random.default_rng(job["seed"])
    try:
        result = scan_frame([skin] + garments, job["scanner"], rng)
    except MeshError as e:  # one bad frame must not lose the others: reported, retried on the next run
        return {"key": job["key"], "error": str(e), "timings": {}, "quality": {}}
    t2 = time.perf_counter()
    path = Path(job["path"])
    if job["kind"] == "canonical":
        arrays = {"scan_v": result.scan_v, "scan_f": result.scan_f, "scan_pc": result.scan_pc,
                  "scan_n": result.scan_n, "pose": pose, "transl": transl,
                  "garment_names": np.array([g.name for g in outfit.garments])}
        for i, (v, f) in enumerate(garments):
            arrays[f"garment{i}_v"], arrays[f"garment{i}_f"] = v, f
        save_npz(path, arrays)
        quality = {}
    else:
        quality = {}
        if job["measure"]:  # before the frame, so a frame on disk always has its measurements beside it
            quality = frame_quality(body, pose, transl, garments, full, result, segments=gap_segments(body, outfit))
            with atomic_write(_quality_path(path), "w") as f:
                json.dump(quality, f, sort_keys=True)
        t2 = time.perf_counter()
        write_frame(path, ScanFrame(pose, transl, result.scan_v, result.scan_f, result.scan_pc, result.scan_n))
    t3 = time.perf_counter()
    timings = {"posing": t1 - t0, **result.timings, "writing": t3 - t2}
    return {"key": job["key"], "timings": timings, "quality": quality, "num_raw_points": result.num_raw_points}


# ----------------------------------------------------------------------------------------- physics
_SOURCE_NAMES = {False: "motion", True: "test_motion", "calibration": "calibration"}
"""Frame source → the name of its simulated sequence (``fite/physics/<name>.npz``)."""


def _simulate_job(job: dict) -> dict:
    """Simulate one motion source through its frames; runs in a worker process (Warp is single-threaded)."""
    from tqdm import tqdm

    from fite.synth.physics import simulate_sequence

    if multiprocessing.parent_process() is not None:
        torch.set_num_threads(1)
    build, outfit = _scene(job["phenotype"], job["outfit"])
    with tqdm(desc=f"physics {job['name']}", unit="frame", position=job["position"],
              disable=not job["progress"]) as bar:
        def advance(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        res = simulate_sequence(outfit, build.body, job["poses"], job["transl"], job["frames"], job["physics"],
                                fps=job["fps"], deform=job["deform"], progress=advance)
    arrays = {"frames": res.frames, "stats": np.array(json.dumps(res.stats))}
    arrays.update({f"garment{i}_v": v.astype(np.float32) for i, v in enumerate(res.garments) if v is not None})
    save_npz(Path(job["path"]), arrays)
    return {"name": job["name"], "stats": res.stats}


def _load_simulation(path: Path, frames: np.ndarray, num_garments: int) -> dict[int, list] | None:
    """Frame index → per garment its simulated vertices (None: posed procedurally) from a cached
    sequence, or None if the cache lacks a frame or is unreadable."""
    if not path.is_file():
        return None
    try:
        z = load_npz(path)
        have = [int(f) for f in z["frames"]]
        garments = [z.get(f"garment{i}_v") for i in range(num_garments)]
    except (OSError, ValueError, KeyError):
        return None
    if not set(int(f) for f in frames) <= set(have):
        return None
    return {f: [None if g is None else g[j] for g in garments] for j, f in enumerate(have)}


def _simulate(out: Path, todo: list[dict], sources: dict, build, outfit_spec: str, physics, deform, fps: float,
              workers: int, progress: bool) -> None:
    """Attach simulated garment vertices (``garments_v``) to every job; one simulation per motion source
    (the canonical pose, the motion, the test motion, the calibration pose), cached in ``fite/physics/``."""
    from fite.synth.garments import make_outfit
    from fite.synth.physics import free_vertices

    outfit = make_outfit(outfit_spec, build)
    num_garments = len(outfit.garments)
    if not any(m.any() for m in free_vertices(outfit, physics)):
        log.info("physics: %s has no free vertices (tight garments follow the procedural deformation)", outfit_spec)
        return
    by_source: dict[str, list[dict]] = {}
    for job in todo:
        by_source.setdefault(job["source"], []).append(job)
    sims = []
    for name, jobs in by_source.items():
        frames = np.unique([j["index"] for j in jobs])
        path = out / "fite" / "physics" / f"{name}.npz"
        if _load_simulation(path, frames, num_garments) is not None:
            continue
        if name == "canonical":
            poses, transl = jobs[0]["pose"][None], jobs[0]["transl"][None]
        else:
            seq = sources[name]
            poses = seq.poses.detach().cpu().numpy().astype(np.float64)
            transl = seq.transl.detach().cpu().numpy().astype(np.float64)
        frames = np.arange(int(frames.max()) + 1)  # every frame it passes through: any later pick, plots
        settings = physics if name != "canonical" else dataclasses.replace(  # the ground truth at rest
            physics, settle_s=physics.settle_s + CANONICAL_EXTRA_SETTLE_S)
        sims.append({"name": name, "path": str(path), "phenotype": jobs[0]["phenotype"], "outfit": outfit_spec,
                     "poses": poses, "transl": transl, "frames": frames, "physics": settings, "deform": deform,
                     "fps": fps, "progress": progress, "position": len(sims)})
    if sims:
        log.info("simulating %d sequence(s) with newton: %s", len(sims), ", ".join(s["name"] for s in sims))
        if workers == 1 or len(sims) == 1:
            done = [_simulate_job(s) for s in sims]
        else:
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(min(workers, len(sims)), mp_context=ctx, initializer=die_with_parent,
                                     initargs=(os.getpid(),)) as pool:
                done = [f.result() for f in as_completed([pool.submit(_simulate_job, s) for s in sims])]
        info = Subject(out).info
        info.setdefault("physics_stats", {}).update({d["name"]: d["stats"] for d in done})
        Subject(out).write_info(info)
    for name, jobs in by_source.items():
        sim = _load_simulation(out / "fite" / "physics" / f"{name}.npz", np.unique([j["index"] for j in jobs]),
                               num_garments)
        for job in jobs:
            job["garments_v"] = sim[job["index"]]


# ----------------------------------------------------------------------------------------- driver
def _quality_path(frame: Path) -> Path:
    """``<subject>/fite/quality/<split>/<name>.json``: a frame's measurements, written before the frame."""
    return frame.parent.parent / "fite" / "quality" / frame.parent.name / f"{frame.stem}.json"


def _recorded_quality(out: Path, jobs) -> dict[str, dict]:
    """The measurements of every job's frame that is on disk (this run's and earlier, killed ones')."""
    quality = {}
    for sp, name, *_ in jobs:
        frame = out / sp / f"{name}.npz"
        q = _quality_path(frame)
        if frame.is_file() and q.is_file():
            try:
                quality[f"{sp}/{name}"] = json.loads(q.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue  # unreadable: the measurement is missing, the frame is not
    return quality


def _settings_record(phenotype, outfit_spec, seq, test_seq, split, every, scanner, deform, seed, jobs) -> dict:
    def motion_info(s):
        return None if s is None else {"name": s.name, "fps": s.fps, "num_frames": s.num_frames}

    return {
        "generator": f"fite synth {__version__}", "phenotype": phenotype, "outfit": outfit_spec,
        "motion": motion_info(seq), "test_motion": motion_info(test_seq), "seed": seed,
        "split": {"kind": split, "every": every if split == "interpolation" else None,
                  **{s: [n for sp, n, _, _ in jobs if sp == s] for s in SPLITS},
                  "source_frames": {s: [i for sp, _, i, _ in jobs if sp == s] for s in SPLITS}},
        "scanner": dataclasses.asdict(scanner), "deform": dataclasses.asdict(deform),
        "gt_canonical": {"file": "fite/gt_canonical.npz", "leg_angle_deg": 15.0},
    }


def _preview(out: Path, paths: list[Path]) -> None:
    from fite.viz import View, contact_sheet, render_mesh, save_png
    from fite.viz.camera import Framing

    pick = [paths[i] for i in pick_frames(len(paths), PREVIEW_FRAMES)]
    scans = [load_npz(p) for p in pick]
    size = 220
    height = max(float(np.ptp(z["scan_v"][:, 1])) for z in scans)
    ppm = 0.9 * size / height
    images, labels = [], []
    for view in (View.named("front"), View.named("side")):
        for p, z in zip(pick, scans, strict=True):
            v = z["scan_v"]
            framing = Framing(0.5 * (v.min(0) + v.max(0)), ppm)
            images.append(render_mesh(v, z["scan_f"], view, size=size, framing=framing, supersample=2))
            labels.append(f"{p.parent.name}/{p.stem} {view.name}")
    save_png(out / "preview.png", contact_sheet(images, len(pick), labels, title=f"{out.name}: scans"))


def _check_settings(out: Path, fresh: bool, record: dict) -> None:
    """Resuming needs the settings the folder was made with; ``fresh`` starts over instead."""
    subject_file = out / "subject.json"
    if not fresh and subject_file.is_file():
        old = Subject(out).info.get("settings")
        if old is not None and json.loads(json.dumps(record)) != old:
            raise ConfigError(f"{subject_file}: the folder was generated with other settings; pass --fresh "
                              "to regenerate it, or choose another --out")


def generate_subject(out_dir: str | os.PathLike, *, phenotype: dict | None = None, outfit_spec: str = "tights",
                     motion="walk", split: str = "interpolation", every: int = 2, test_motion=None,
                     frames: int | None = None, test_frames: int | None = None, test_keep: int | None = None,
                     fps: float = 30.0,
                     seconds: float = 4.0, scanner: ScannerSettings | None = None,
                     deform: DeformOptions | None = None, calibration: int = 0, seed: int = 0,
                     workers: int = 2,
                     body_surface: str = "full", physics=None, fresh: bool = False, measure: bool = True,
                     preview: bool = True, progress: bool = False) -> SynthReport:
    """Generate a synthetic clothed subject (see the module docstring).

    Args:
        out_dir: the subject folder (created).
        phenotype: Anny phenotype keywords (:func:`fite.body.anny.build_anny`); None: the adult default.
        outfit_spec: ``tights`` | ``skirt`` | ``long-dress`` | ``.mhclo`` paths joined by commas.
        motion: a MotionSequence, ``.bvh``/``.npz`` path or procedural name; fps/seconds as in
            :func:`resolve_motion`.
        split, every, test_motion: the split (see the module docstring).
        frames, test_frames: frames taken evenly from the motion (None: all); test_frames defaults to frames.
        test_keep: scan only this many frames of each test set, evenly spaced (first and last kept: the
            frames ``fite evaluate --frames test_keep`` measures); None: all.
        scanner, deform: scanner and garment deformation settings (None: the defaults).
        calibration: training frames ``calibration_00`` … held in the ``a-pose`` calibration pose.
        body_surface: the skin the scanner sees: ``full`` (the whole posed body; skin inside the clothes
            is dropped by the scanner's winding test or hidden by the cloth, and skin that a deep bend
            pushes out through the cloth stays visible) or ``visible`` (:func:`pose_body_visible`: the
            faces hidden in the rest pose are removed, so cloth pushed into a limb is scanned).
        physics: :class:`fite.synth.physics.PhysicsSettings` to simulate the loose garments through each
            motion (one sequence per worker, cached in ``fite/physics/``), or None for the procedural
            deformation.
        seed: seeds every frame's scanner and sampler (frame-wise, so results do not depend on workers).
        workers: worker processes (1: run in this process).
        fresh: delete existing frames first instead of skipping them.
        measure: record :func:`frame_quality` per frame in ``subject.json``.
        preview: write ``preview.png``.
        progress: tqdm bar on stderr.

    Raises:
        ConfigError: bad settings, or an existing folder made with other settings (without ``fresh``).
    """
    from tqdm import tqdm

    from fite.body.anny import build_anny

    t_start = time.perf_counter()
    scanner = (scanner or ScannerSettings()).validate()
    deform = deform or DeformOptions()
    if body_surface not in ("full", "visible"):
        raise ConfigError(f"body_surface {body_surface!r}: expected 'full' or 'visible'")
    if workers < 1:
        raise ConfigError(f"--workers {workers}: expected a positive count")
    phenotype = dict(phenotype or {})
    build = build_anny(**phenotype)
    body = build.body
    seq = resolve_motion(motion, body, fps=fps, seconds=seconds)
    test_seq = None if test_motion is None else resolve_motion(test_motion, body, fps=fps, seconds=seconds)
    jobs = _jobs(seq, test_seq, split, every, frames, test_frames, test_keep)
    sources = {False: seq, True: test_seq}
    if calibration < 0:
        raise ConfigError(f"--calibration {calibration}: expected a frame count ≥ 0")
    if calibration:
        from fite.motion.procedural import procedural_motion

        sources["calibration"] = procedural_motion("a-pose", body, seconds=calibration / fps, fps=fps)
        jobs += [("train", f"calibration_{k:02d}", k, "calibration") for k in range(calibration)]
    from fite.synth.garments import make_outfit

    make_outfit(outfit_spec, build)  # fail early, here, on a bad outfit
    out = Path(out_dir)
    record = _settings_record(phenotype, outfit_spec, seq, test_seq, split, every, scanner, deform, seed, jobs)
    record["body_surface"] = body_surface
    record["calibration"] = int(calibration)
    if physics is not None:
        from fite.synth.physics import settings_record

        physics = physics.validate()
        record["physics"] = settings_record(physics)
    _check_settings(out, fresh, record)
    with owned_folder(out, SUBJECT_KIND, legacy_marker="subject.json", fresh=fresh):
        body.save(out / "body.npz")
        info = {} if fresh else Subject(out).info  # resuming keeps the measurements of earlier runs
        Subject(out).write_info({**info, "settings": record})
        common = {"phenotype": json.dumps(phenotype, sort_keys=True), "outfit": outfit_spec, "deform": deform,
                  "scanner": scanner, "measure": measure,
                  "body_surface": body_surface}
        todo, skipped = [], 0
        canonical = out / "fite" / "gt_canonical.npz"
        if not canonical.is_file():
            todo.append({**common, "kind": "canonical", "key": "fite/gt_canonical", "path": str(canonical),
                         "source": "canonical", "index": 0,
                         "pose": body.canonical_pose(15.0).detach().cpu().numpy().astype(np.float64),
                         "transl": np.zeros(3), "seed": [seed, 2, 0]})
        for sp, name, i, from_test in jobs:
            path = out / sp / f"{name}.npz"
            if path.is_file():
                skipped += 1
                continue
            s = sources[from_test]
            todo.append({**common, "kind": "frame", "key": f"{sp}/{name}", "path": str(path),
                         "source": _SOURCE_NAMES[from_test], "index": int(i),
                         "pose": s.poses[i].detach().cpu().numpy().astype(np.float64),
                         "transl": s.transl[i].detach().cpu().numpy().astype(np.float64),
                         "seed": [seed, 3 if from_test == "calibration" else int(from_test), i]})
        if physics is not None and todo:
            _simulate(out, todo, {_SOURCE_NAMES[k]: v for k, v in sources.items()}, build, outfit_spec, physics,
                      deform, fps, workers, progress)
        results = []
        with tqdm(total=len(todo), desc=f"synth {out.name}", unit="frame", disable=not progress) as bar:
            if workers == 1 or len(todo) <= 1:
                for job in todo:
                    results.append(_run_job(job))
                    bar.update()
            else:
                ctx = multiprocessing.get_context("spawn")
                with ProcessPoolExecutor(min(workers, len(todo)), mp_context=ctx, initializer=die_with_parent,
                                         initargs=(os.getpid(),)) as pool:
                    for fut in as_completed([pool.submit(_run_job, job) for job in todo]):
                        results.append(fut.result())
                        bar.set_postfix_str(f"poisson {results[-1]['timings'].get('poisson', 0.0):.1f}s")  # 0: failed
                        bar.update()
        failed = {r["key"]: r["error"] for r in results if "error" in r}
        frames_done = [r for r in results if r["key"] != "fite/gt_canonical" and "error" not in r]
        timings = {k: float(sum(r["timings"].get(k, 0.0) for r in frames_done)) for k in STAGES}
        written = {s: sum(r["key"].startswith(s + "/") for r in frames_done) for s in SPLITS}
        if not any(sp == "extrapolation" for sp, *_ in jobs):  # an optional split: listed only when made
            written.pop("extrapolation")
        quality = {**_recorded_quality(out, jobs), **{r["key"]: r["quality"] for r in frames_done if r["quality"]}}
        info = Subject(out).info
        info.setdefault("quality", {}).update(quality)
        info["timings_last_run"] = {"frames": len(frames_done), "seconds": timings}
        info["failed_last_run"] = failed
        Subject(out).write_info(info)
        if preview:
            paths = sorted((out / sp / f"{name}.npz" for sp, name, *_ in jobs  # fite's frames, not others
                            if sp in ("train", "test") and (out / sp / f"{name}.npz").is_file()),
                           key=lambda p: (p.stem, p.parent.name))  # in motion order
            if paths:
                _preview(out, paths)
        return SynthReport(out, written, skipped, timings, quality, time.perf_counter() - t_start, failed)
