"""Small synthetic bodies and helpers shared by the tests and the benchmarks (no external data)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import torch
import trimesh

from fite.body.skinned_body import SMPL_JOINT_NAMES, SMPL_PARENTS, SkinnedBody

# Approximate SMPL T-pose joint positions (metres, canonical frame: Y up, +Z front, +X left).
SMPL_LIKE_JOINTS = np.array(
    [
        [0.00, 0.93, 0.00],
        [0.09, 0.84, 0.00],
        [-0.09, 0.84, 0.00],
        [0.00, 1.03, -0.01],
        [0.10, 0.47, 0.00],
        [-0.10, 0.47, 0.00],
        [0.00, 1.16, 0.00],
        [0.09, 0.08, -0.03],
        [-0.09, 0.08, -0.03],
        [0.00, 1.22, 0.01],
        [0.11, 0.02, 0.10],
        [-0.11, 0.02, 0.10],
        [0.00, 1.44, -0.01],
        [0.08, 1.36, 0.00],
        [-0.08, 1.36, 0.00],
        [0.00, 1.52, 0.03],
        [0.18, 1.38, -0.01],
        [-0.18, 1.38, -0.01],
        [0.44, 1.38, -0.02],
        [-0.44, 1.38, -0.02],
        [0.70, 1.38, -0.01],
        [-0.70, 1.38, -0.01],
        [0.79, 1.38, -0.01],
        [-0.79, 1.38, -0.01],
    ]
)


def _soft_bone_weights(
    v: np.ndarray, joints: np.ndarray, parents: list[int], sigma: float
) -> np.ndarray:
    """Weights from the distance of each vertex to each bone segment (parent joint -> joint), softmaxed."""
    J = len(joints)
    d2 = np.empty((len(v), J))
    for j in range(J):
        a = joints[parents[j]] if parents[j] >= 0 else joints[j]
        b = joints[j]
        # Segment owned by joint j: from j towards its first child, else a point; use parent->j for roots' kids.
        kids = [k for k in range(J) if parents[k] == j]
        end = joints[kids[0]] if kids else b + (b - a) * 0.5
        ab = end - b
        t = np.clip(((v - b) @ ab) / max(float(ab @ ab), 1e-12), 0, 1)
        d2[:, j] = ((v - (b + t[:, None] * ab)) ** 2).sum(1)
    logits = -d2 / sigma**2
    logits -= logits.max(1, keepdims=True)
    w = np.exp(logits)
    return w / w.sum(1, keepdims=True)


def tiny_body() -> SkinnedBody:
    """A 6-joint lower body (pelvis, hips, spine1, knees), about 300 vertices, SMPL joint names."""
    idx = [0, 1, 2, 3, 4, 5]
    joints = SMPL_LIKE_JOINTS[idx]
    parents = [-1, 0, 0, 0, 1, 2]
    parts = [
        trimesh.creation.cylinder(
            radius=0.13, height=0.35, sections=16, transform=_tf_at((0, 1.05, 0))
        )
    ]
    for x in (0.1, -0.1):
        parts.append(
            trimesh.creation.cylinder(
                radius=0.06, height=0.85, sections=12, transform=_tf_at((x, 0.45, 0))
            )
        )
    mesh = trimesh.util.concatenate(parts)
    mesh = mesh.subdivide()
    v = np.asarray(mesh.vertices)
    w = _soft_bone_weights(v, joints, parents, sigma=0.08)
    return SkinnedBody(
        vertices=torch.from_numpy(v),
        faces=torch.from_numpy(np.asarray(mesh.faces, dtype=np.int64)),
        weights=torch.from_numpy(w),
        joints=torch.from_numpy(joints.copy()),
        parents=torch.tensor(parents, dtype=torch.long),
        joint_names=tuple(SMPL_JOINT_NAMES[i] for i in idx),
        tpose=torch.zeros(6, 3, dtype=torch.float64),
        source=json.dumps({"model": "tiny"}),
    ).validate()


def smpl_like_body() -> SkinnedBody:
    """A 24-joint body in SMPL's layout and T-pose: one small sphere per joint plus limb tubes."""
    parents = list(SMPL_PARENTS)
    parts = []
    for j, p in enumerate(parents):
        parts.append(
            trimesh.creation.icosphere(subdivisions=1, radius=0.03).apply_translation(
                SMPL_LIKE_JOINTS[j]
            )
        )
        if p >= 0:
            a, b = SMPL_LIKE_JOINTS[p], SMPL_LIKE_JOINTS[j]
            if np.linalg.norm(b - a) > 0.05:
                parts.append(
                    trimesh.creation.cylinder(radius=0.025, segment=np.stack([a, b]), sections=8)
                )
    mesh = trimesh.util.concatenate(parts)
    v = np.asarray(mesh.vertices)
    w = _soft_bone_weights(v, SMPL_LIKE_JOINTS, parents, sigma=0.05)
    return SkinnedBody(
        vertices=torch.from_numpy(v),
        faces=torch.from_numpy(np.asarray(mesh.faces, dtype=np.int64)),
        weights=torch.from_numpy(w),
        joints=torch.from_numpy(SMPL_LIKE_JOINTS.copy()),
        parents=torch.tensor(parents, dtype=torch.long),
        joint_names=SMPL_JOINT_NAMES,
        tpose=torch.zeros(24, 3, dtype=torch.float64),
        source=json.dumps({"model": "smpl-like"}),
    ).validate()


def random_pose(
    num_joints: int,
    *,
    batch: int | None = None,
    scale: float = 0.6,
    rng: np.random.Generator | None = None,
) -> torch.Tensor:
    """Random axis-angle poses with angles up to about ``scale`` radians, float64."""
    rng = np.random.default_rng(0) if rng is None else rng
    shape = (num_joints, 3) if batch is None else (batch, num_joints, 3)
    return torch.from_numpy(rng.uniform(-scale, scale, size=shape) / np.sqrt(3))


def dense_body(b: SkinnedBody, max_edge: float = 0.03) -> SkinnedBody:
    """``b`` with its long triangles split to ``max_edge`` edges (weights interpolated barycentrically),
    so that its vertices sample its surface evenly, as a scanned body's do."""
    v, f = b.vertices.numpy(), b.faces.numpy()
    v2, f2, src = trimesh.remesh.subdivide_to_size(v, f, max_edge=max_edge, return_index=True)
    w = b.weights.numpy()
    corners = v2[f2].reshape(-1, 3)
    bary = trimesh.triangles.points_to_barycentric(np.repeat(v[f[src]], 3, axis=0), corners)
    w_corner = np.einsum("nk,nkj->nj", bary, np.repeat(w[f[src]], 3, axis=0))
    w2 = np.zeros((len(v2), w.shape[1]))
    w2[f2.reshape(-1)] = w_corner
    w2 = np.clip(w2, 0.0, None)
    w2 /= w2.sum(1, keepdims=True)
    return dataclasses.replace(b, vertices=torch.from_numpy(v2), faces=torch.from_numpy(f2.astype(np.int64)),
                               weights=torch.from_numpy(w2), _hash=[]).validate()


def procedural_poses(body: SkinnedBody, n: int, seed: int, motion: str = "range-of-motion") -> torch.Tensor:
    """``n`` frames of a procedural motion (by default the range of motion: arms up, forward and crossed,
    bends, twists, knee raises, squats) picked at random, with 0.05 rad of noise; the root unrotated."""
    from fite.motion.procedural import procedural_motion

    seq = procedural_motion(motion, body, seconds=12.0, fps=5.0)
    g = torch.Generator().manual_seed(seed)
    pick = torch.randperm(len(seq.poses), generator=g)[:n]
    pose = seq.poses[pick].to(torch.float64) + 0.05 * torch.randn(n, body.num_joints, 3, generator=g,
                                                                   dtype=torch.float64)
    pose[:, 0] = 0.0
    return pose


def _tf_at(t) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = t
    return m


def write_point_subject(root, body: SkinnedBody, *, num_train: int = 4, num_test: int = 2, seed: int = 0,
                        offset: float = 0.0, points: int = 600):
    """A stage-2 subject folder: ``body.npz`` and frames of ``points`` surface samples of the body in
    random poses (root unrotated, random translation), pushed out along the normals by ``offset``."""
    from pathlib import Path

    from fite.data import ScanFrame, write_frame
    from fite.geometry.sampling import sample_surface

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    body.save(root / "body.npz")
    rng = np.random.default_rng(seed)
    f = body.faces.numpy()
    for split, count in (("train", num_train), ("test", num_test)):
        for i in range(count):
            pose = body.tpose.clone() + random_pose(body.num_joints, scale=0.3, rng=rng).reshape(-1, 3)
            pose[0] = 0.0
            s = sample_surface(body.posed_vertices(pose).numpy(), f, points, rng=rng)
            transl = rng.uniform(-0.2, 0.2, 3)
            pc = s.points + offset * s.normals + transl
            write_frame(root / split / f"{i:04d}.npz",
                        ScanFrame(pose.numpy(), transl, scan_pc=pc.astype(np.float32),
                                  scan_n=s.normals.astype(np.float32)))
    return root


def write_template_subject(root, body: SkinnedBody, *, frames: int = 3, resolution: int = 32):
    """A stage-1 subject folder: ``body.npz``, a ``resolution``³ skinning field and ``frames`` closed scans
    (the body posed at random, lifted 0.1 m)."""
    from pathlib import Path

    from fite.data import ScanFrame, write_frame
    from fite.skinning import SkinningConfig, solve_skinning_field
    from fite.skinning.io import save_skinning_field

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    body.save(root / "body.npz")
    field = solve_skinning_field(body, SkinningConfig(resolution=resolution)).field
    save_skinning_field(root / "fite" / "skinning.npz", field, body.posed_vertices(field.canonical_pose).numpy())
    for k in range(frames):
        pose = random_pose(body.num_joints, scale=0.3, rng=np.random.default_rng(k)).numpy()
        pose[0] = 0
        v = body.posed_vertices(torch.from_numpy(pose)).numpy()
        write_frame(root / "train" / f"{k:05d}.npz",
                    ScanFrame(pose=pose, transl=np.array([0.0, 0.1, 0.0]), scan_v=v + [0, 0.1, 0],
                              scan_f=body.faces.numpy(), name=f"{k:05d}"))
    return root


def write_closed_subject(root, body: SkinnedBody, splits=(("train", 3), ("test", 2))):
    """A subject whose frames carry both what the implicit baselines train on (the closed posed body) and
    what the metrics read (800 points and normals sampled on it); ``splits`` names (split, count)."""
    from pathlib import Path

    from fite.data import ScanFrame, write_frame
    from fite.geometry.sampling import sample_surface

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    body.save(root / "body.npz")
    rng = np.random.default_rng(0)
    f = body.faces.numpy()
    for split, count in splits:
        for i in range(count):
            pose = random_pose(body.num_joints, scale=0.3, rng=rng).numpy().reshape(-1, 3)
            pose[0] = 0
            v = body.posed_vertices(torch.from_numpy(pose)).numpy()
            s = sample_surface(v, f, 800, rng=rng)
            t = np.array([0.0, 0.1, 0.0])
            write_frame(root / split / f"{i:04d}.npz",
                        ScanFrame(pose=pose, transl=t, scan_v=v + t, scan_f=f, scan_pc=(s.points + t).astype(np.float32),
                                  scan_n=s.normals.astype(np.float32), name=f"{i:04d}"))
    return root


def template_config(**overrides):
    """Stage-1 settings for tests: a 4×32 network and 6 steps, seconds end to end on :func:`tiny_body`."""
    from fite.template.config import TemplateConfig

    cfg = TemplateConfig(width=32, depth=4, skip_layer=2, batch_size=2, points_per_frame=200,
                         global_points_per_frame=25, pool_points=500, hand_points=50, hand_pool=500, steps=6,
                         log_every=2, checkpoint_every=3, resolution=32, coarse_resolution=16, num_points=200,
                         correspondences="pool", global_box="scaled", mesh_resolution=None)
    return dataclasses.replace(cfg, **overrides).validate()


def avatar_config(**overrides):
    """Stage-2 settings for tests: 32² posmaps, 400 points, 2 epochs; seconds per run on tiny subjects."""
    from fite.avatar.config import AvatarConfig

    cfg = AvatarConfig(posmap_size=32, num_points=400, scan_points=400, nf=4, c_pose=8, c_geom=8, hidden=32,
                       corrector_hidden=8, epochs=2, batch_size=2, normal_start_epoch=1, decay_start=1,
                       checkpoint_every=2, log_every=1, preview_every=0, fit_iterations=4)
    return dataclasses.replace(cfg, **overrides).validate()


def write_config(path, section: str, cfg) -> str:
    """Write ``cfg`` as a ``--config`` file of ``section``; returns the path as text (for command lines)."""
    import yaml

    from fite._util.settings import to_plain

    with open(path, "w", encoding="utf-8") as f:
        yaml.safe_dump({section: to_plain(cfg)}, f, sort_keys=False)
    return str(path)


def config_file(section: str) -> str:
    """A ``--config`` file of the test settings of ``section`` (``template`` or ``avatar``), written once
    per process into the temporary folder."""
    import os
    import tempfile
    from pathlib import Path

    path = Path(tempfile.gettempdir()) / f"fite-test-config-{os.getpid()}" / f"{section}.yaml"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        cfg = {"template": template_config, "avatar": avatar_config}[section]()
        write_config(path, section, cfg)
    return str(path)


def free_port() -> int:
    """A TCP port on localhost nobody listens on now (for a test's process group)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _train_rank(rank: int, world: int, port: int, paths: list, cfg, run_dir: str, seed: int,
                stop_after: int | None, resume: bool, fail_at: int | None) -> None:
    """One rank of :func:`train_ranks` (a spawned process, one thread)."""
    import os

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    import torch.distributed as dist

    from fite import runtime

    runtime.setup(num_threads=1)  # as `fite train` does: denormals flushed, one thread

    from fite._util.distributed import from_env
    from fite.avatar.run import subject_datas
    from fite.avatar.train import load_frames, train_avatar

    ctx = from_env()
    subjects, datas = subject_datas([str(p) for p in paths], cfg, True, seed)
    frames = [f for i, s in enumerate(subjects) for f in load_frames(s, i, cfg, seed=seed)]
    if fail_at is not None and rank == world - 1:
        train_avatar(datas, frames, cfg, run_dir=run_dir, seed=seed, resume=resume, stop_after=fail_at,
                     dist_ctx=ctx)
        os._exit(3)  # dies without a word, as a killed process would
    train_avatar(datas, frames, cfg, run_dir=run_dir, seed=seed, resume=resume, stop_after=stop_after,
                 dist_ctx=ctx)
    dist.destroy_process_group()


def train_ranks(world: int, paths: list, cfg, run_dir, *, seed: int = 0, stop_after: int | None = None,
                resume: bool = False, fail_at: int | None = None, timeout_s: float = 180.0) -> list[int]:
    """Train stage 2 on ``world`` spawned CPU processes (gloo) as ``torchrun`` would run them, stand-in
    templates; returns the processes' exit codes (``fail_at``: the last rank dies after that step)."""
    import multiprocessing
    import os
    import time

    ctx = multiprocessing.get_context("spawn")
    port = free_port()
    os.environ.setdefault("FITE_DIST_TIMEOUT", "20")
    procs = [ctx.Process(target=_train_rank, args=(r, world, port, list(paths), cfg, str(run_dir), seed,
                                                   stop_after, resume, fail_at)) for r in range(world)]
    for p in procs:
        p.start()
    deadline = time.monotonic() + timeout_s
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.is_alive():
            p.kill()
            p.join()
    return [p.exitcode for p in procs]
