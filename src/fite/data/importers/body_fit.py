"""Fit a body's shape and per-frame poses to raw clothed scans (points with outward normals).

One shape for the whole sequence and a pose + translation per frame, such that the body lies inside
the clothing and touches it where the clothing is tight. The objective, per frame (correspondences
by nearest neighbour, recomputed every iteration, gradients through the body's points):

- scan → body: ρ(|p − x|) of each scan point p to its nearest posed body point x, with ρ(r) =
  r²/(r² + σ²) (Geman–McClure, σ = ``robust_m``): tight cloth pulls, loose cloth barely does;
- body → scan: ρ(|x − p|) of each body point to its nearest scan point;
- outside: relu((x − p)·n_p)², the body point outside the scan's surface (n_p the scan's outward
  normal there), weighted heavily: the body may sit anywhere inside loose cloth, never outside it;
- priors: small poses, per-joint angle limits (and no knee hyperextension), a shape prior, the
  body's height when the user gives it, and the change of the local pose between consecutive frames
  (the scans are a sequence unless ``ordered`` is off).

The optimisation guards against wrong minima in three steps. (1) Global search: every turn about the
up axis (``yaw_candidates``) × start pose (rest, T-pose), placed at the scan's bounding-box centre, is
refined briefly on a coarse problem; the ``search_keep`` best of each frame, each with its front/back
twin, are refined fully and the lowest energy wins; with ordered frames the choice is made for the
sequence as a whole, a root that turns between neighbours paying ``w_turn`` times the squared angle.
(2) Limb trials: each limb is pointed along fixed directions relative to the body (an arm's elbow also
bent), refined briefly, and keeps its best trial. (3) Shape, poses and translations are fitted
together (Adam, ``iterations``), the kernel shrinking from ``robust_start_m`` to ``robust_m`` and the
outside term ramped in after the first quarter.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from fite.body import (
    axis_angle_to_matrix,
    forward_kinematics,
    matrix_to_axis_angle,
    rotation_between,
    skin_points,
)
from fite.body.shape_space import ShapeSpace, body_height
from fite.errors import ConfigError
from fite.geometry.knn import KDTree

__all__ = ["BodyFitSettings", "DEFAULT_BODY_FIT", "FitScan", "BodyFit", "fit_body", "joint_limits"]

OUTSIDE_MM = 5.0
"""A body vertex counts as outside the scan beyond this distance outside its surface (the residuals)."""

# Largest rotation (radians) of each joint, by a word in its name; unlisted joints: 1.0.
_LIMITS = (("knee", 2.6), ("elbow", 2.6), ("shoulder", 2.6), ("hip", 2.4), ("spine", 0.6), ("neck", 0.8),
           ("head", 0.8), ("collar", 0.9), ("wrist", 1.4), ("hand", 0.8), ("ankle", 0.9), ("foot", 0.6),
           ("toe", 0.6))


@dataclass(frozen=True)
class BodyFitSettings:
    """Settings of :func:`fit_body` (weights multiply mean terms over points and frames)."""

    ordered: bool = True
    """The frames are a sequence (sorted by name): consecutive local poses are kept close."""
    w_turn: float = 0.1
    """Ordered frames in one world frame: the search's choice of start pays this times the squared angle
    (radians) by which the root turns from one frame to the next, so one frame does not flip front to
    back against its neighbours (a flip costs about 1, a turn of 0.3 rad 0.01). 0: each frame alone."""
    scan_points: int = 3000
    """Scan points per frame in the objective (drawn once, seeded)."""
    body_points: int = 6000
    """Body vertices in the objective (evenly drawn once, seeded)."""
    yaw_candidates: int = 12
    search_keep: int = 3
    search_iterations: int = 60
    limb_iterations: int = 20
    """Steps of each limb trial (0: no limb search)."""
    search_points: int = 800
    """Scan and body points per frame while every start is tried (the first, coarse round)."""
    iterations: int = 300
    lr_pose: float = 0.02
    lr_transl: float = 0.01
    lr_shape: float = 0.05
    robust_m: float = 0.03
    robust_start_m: float = 0.2
    """σ of the robust kernel shrinks from this to ``robust_m`` (graduated non-convexity): wide basins first."""
    w_scan: float = 1.0
    w_body: float = 0.1
    """Low: a high body → scan weight pulls limbs hidden under cloth towards it (measured on CMU scans);
    skin-tight scans recover shape best with 1."""
    w_outside: float = 2000.0
    w_pose: float = 1e-4
    w_limits: float = 1.0
    w_smooth: float = 0.05
    w_shape: float = 0.01
    w_height: float = 100.0
    height_m: float | None = None
    """The subject's height (metres, rest pose) when known; None: fitted freely."""
    seed: int = 0

    def validate(self) -> BodyFitSettings:
        for name in ("scan_points", "body_points", "yaw_candidates", "search_keep", "iterations", "search_points"):
            if getattr(self, name) < 1:
                raise ConfigError(f"body fit: {name} {getattr(self, name)}: expected >= 1")
        if self.search_iterations < 0:
            raise ConfigError(f"body fit: search_iterations {self.search_iterations}: expected >= 0")
        if self.robust_m <= 0:
            raise ConfigError(f"body fit: robust_m {self.robust_m}: expected > 0")
        if self.height_m is not None and not 0.5 <= self.height_m <= 2.5:
            raise ConfigError(f"--height {self.height_m}: expected the subject's height in metres (0.5 to 2.5)")
        return self


DEFAULT_BODY_FIT = BodyFitSettings()


@dataclass(frozen=True)
class FitScan:
    """One frame to fit: (N, 3) float64 points and unit outward normals in a Y-up frame, metres."""

    name: str
    points: np.ndarray
    normals: np.ndarray


@dataclass
class BodyFit:
    """The fit: ``shape`` (S,) parameters of the space, ``poses`` (F, J, 3) axis-angle, ``transl`` (F, 3),
    and per frame: mean scan → body and body → scan distances (mm), the share of body vertices more
    than 5 mm outside the scan, the start the search chose (yaw in degrees, start pose)."""

    shape: Tensor
    poses: Tensor
    transl: Tensor
    scan_to_body_mm: np.ndarray
    body_to_scan_mm: np.ndarray
    outside_share: np.ndarray
    start: list[dict] = field(default_factory=list)
    history: list[float] = field(default_factory=list)
    seconds: float = 0.0
    """Wall time of the whole fit (search, limb trials, joint fit, residuals)."""


def joint_limits(names: tuple[str, ...]) -> Tensor:
    """(J,) largest rotation angle of each joint, by its name (the root: unlimited)."""
    out = []
    for j, name in enumerate(names):
        low = name.lower()
        out.append(math.inf if j == 0 else next((a for w, a in _LIMITS if w in low), 1.0))
    return torch.tensor(out, dtype=torch.float64)


def _robust(r2: Tensor, sigma: float) -> Tensor:
    return r2 / (r2 + sigma * sigma)


class _Problem:
    """The scans' sampled points, their KD-trees and the body's sampled vertices."""

    def __init__(self, space: ShapeSpace, scans: list[FitScan], s: BodyFitSettings) -> None:
        rng = np.random.default_rng(s.seed)
        self.space, self.s = space, s
        t = space.template
        V = t.num_vertices
        self.vidx = torch.from_numpy(np.sort(rng.choice(V, min(V, s.body_points), replace=False)))
        self.weights = t.weights.to(torch.float64)[self.vidx]
        self.parents = t.parents
        self.limits = joint_limits(t.joint_names)
        self.knees = torch.tensor([j for j, n in enumerate(t.joint_names) if "knee" in n.lower()], dtype=torch.int64)
        self.points = [torch.from_numpy(sc.points[rng.choice(len(sc.points), min(len(sc.points), s.scan_points),
                                                             replace=False)]) for sc in scans]
        self.trees = [KDTree(sc.points) for sc in scans]
        self.full = scans

    def posed(self, v_rest: Tensor, j_rest: Tensor, pose: Tensor, transl: Tensor) -> Tensor:
        """(B, K, 3) posed body sample points."""
        kin = forward_kinematics(pose, j_rest, self.parents, transl)
        return skin_points(v_rest[self.vidx], self.weights, kin.A)

    def terms(self, x: Tensor, frames: list[int], sigma: float) -> dict[str, Tensor]:
        """Per-frame data terms (B,) for posed body points ``x`` (B, K, 3) of ``frames``, kernel width σ."""
        xs = x.detach().numpy()
        rows = x.unbind(0)  # not x[b]: each select's backward would allocate all of x (quadratic in B)
        scan_t, body_t, out_t = [], [], []
        for b, f in enumerate(frames):
            sc = self.full[f]
            _, i_bs = self.trees[f].query(xs[b])
            p = torch.from_numpy(sc.points[i_bs])
            n = torch.from_numpy(sc.normals[i_bs])
            diff = rows[b] - p
            body_t.append(_robust((diff ** 2).sum(-1), sigma).mean())
            out_t.append((torch.relu((diff * n).sum(-1)) ** 2).mean())
            _, i_sb = KDTree(xs[b]).query(self.points[f].numpy())
            r2 = ((self.points[f] - rows[b][torch.from_numpy(i_sb)]) ** 2).sum(-1)
            scan_t.append(_robust(r2, sigma).mean())
        return {"scan": torch.stack(scan_t), "body": torch.stack(body_t), "outside": torch.stack(out_t)}

    def pose_priors(self, pose: Tensor) -> Tensor:
        """(B,) small-pose and joint-limit penalties."""
        s = self.s
        local = pose[:, 1:]
        small = (local ** 2).sum((1, 2))
        angle = pose.norm(dim=-1)
        over = torch.relu(angle - self.limits.to(pose.dtype)).pow(2).sum(1)
        knee = pose[:, self.knees]
        hyper = torch.relu(-knee[..., 0] - 0.1).pow(2).sum(1) + torch.relu(knee[..., 1:].abs() - 0.4).pow(2).sum((1, 2))
        return s.w_pose * small + s.w_limits * (over + hyper)

    def energy(self, v_rest: Tensor, j_rest: Tensor, pose: Tensor, transl: Tensor, frames: list[int],
               sigma: float | None = None, outside: float = 1.0) -> tuple[Tensor, Tensor]:
        """Per-frame energies (B,) without the sequence terms, and the posed sample points; ``sigma``
        the kernel width (None: ``robust_m``), ``outside`` a factor on the outside term's weight."""
        s = self.s
        x = self.posed(v_rest, j_rest, pose, transl)
        t = self.terms(x, frames, s.robust_m if sigma is None else sigma)
        e = (s.w_scan * t["scan"] + s.w_body * t["body"] + outside * s.w_outside * t["outside"]
             + self.pose_priors(pose))
        return e, x


def _yaw_pose(base: Tensor, yaw: float) -> Tensor:
    """``base`` (J, 3) with its root turned by ``yaw`` about +Y (applied after the root's own rotation)."""
    p = base.clone()
    R = axis_angle_to_matrix(torch.tensor([0.0, yaw, 0.0], dtype=torch.float64))
    p[0] = matrix_to_axis_angle(R @ axis_angle_to_matrix(base[0].to(torch.float64)))
    return p


def _bbox_centre(x: np.ndarray) -> np.ndarray:
    return 0.5 * (x.min(0) + x.max(0))


def _sigma(s: BodyFitSettings, i: int, steps: int) -> float:
    """The kernel width at step ``i`` of ``steps``: geometric from robust_start_m to robust_m over the
    first half, then robust_m."""
    t = min(1.0, i / max(1.0, 0.5 * steps))
    return s.robust_start_m * (s.robust_m / s.robust_start_m) ** t


def _outside_ramp(i: int, steps: int) -> float:
    """The outside term's factor at step ``i``: 0 in the first quarter (limbs may pass through the
    cloth while they find their place), rising to 1 at the half."""
    return float(np.clip((i / max(1.0, steps) - 0.25) / 0.25, 0.0, 1.0))


def _adam(params: list[tuple[Tensor, float]], steps: int):
    opt = torch.optim.Adam([{"params": [p], "lr": lr} for p, lr in params])
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(steps, 1), eta_min=0.0)
    return opt, sched


def _refine(prob: _Problem, v0: Tensor, j0: Tensor, pose: Tensor, transl: Tensor, owners: list[int],
            steps: int, desc: str, progress: bool) -> tuple[Tensor, Tensor, Tensor]:
    """Adam on pose and translation of independent problems (one per row, ``owners`` their frames),
    the kernel shrinking and no outside term; the refined rows and their energies."""
    s = prob.s
    pose = pose.clone().requires_grad_(True)
    transl = transl.clone().requires_grad_(True)
    opt, sched = _adam([(pose, s.lr_pose), (transl, s.lr_transl)], steps)
    for i in tqdm(range(steps), desc=desc, file=sys.stderr, disable=not progress):
        opt.zero_grad()
        e, _ = prob.energy(v0, j0, pose, transl, owners, _sigma(s, i, steps), outside=0.0)
        e.sum().backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        e, _ = prob.energy(v0, j0, pose, transl, owners, _sigma(s, steps, steps), outside=0.0)
    return pose.detach(), transl.detach(), e


def _search(prob: _Problem, coarse: _Problem, v0: Tensor, j0: Tensor, starts: list[tuple[str, Tensor]],
            progress: bool) -> tuple[Tensor, Tensor, list[dict]]:
    """Per frame: the best start over yaw × start pose; (F, J, 3), (F, 3), what was chosen.

    Every start of every frame, placed at the scan's bounding-box centre, is refined briefly on the
    ``coarse`` problem (fewer points); the ``search_keep`` best of each frame, each with its front/back
    twin (a turn by half a circle often fits nearly as well at first), are refined fully on ``prob``, and
    the lowest energy wins.
    """
    s = prob.s
    F = len(prob.full)
    Y = s.yaw_candidates
    yaws = [2 * math.pi * k / Y for k in range(Y)]
    cands = [(name, yaw, _yaw_pose(p, yaw)) for name, p in starts for yaw in yaws]
    C = len(cands)
    with torch.no_grad():
        poses = torch.stack([c[2] for c in cands])
        x0 = prob.posed(v0, j0, poses, torch.zeros(C, 3, dtype=torch.float64)).numpy()
    centres = torch.from_numpy(np.stack([_bbox_centre(x) for x in x0]))
    scan_centres = torch.from_numpy(np.stack([_bbox_centre(sc.points) for sc in prob.full]))
    owners = [f for f in range(F) for _ in range(C)]
    pose = poses.repeat(F, 1, 1)
    transl = (scan_centres[:, None] - centres[None]).reshape(F * C, 3)
    steps = max(1, s.search_iterations // 3)
    _, _, e = _refine(coarse, v0, j0, pose, transl, owners, steps, "body fit: search starts", progress)
    e = e.reshape(F, C)
    rows, infos = [], []
    for f in range(F):
        keep: list[int] = []
        for c in torch.argsort(e[f])[: s.search_keep].tolist():
            twin = (c // Y) * Y + (c + Y // 2) % Y
            keep += [k for k in (c, twin) if k not in keep]
        rows += [f * C + c for c in keep]
        infos += [{"start_pose": cands[c][0], "yaw_deg": round(math.degrees(cands[c][1]), 1),
                   "search_energy_coarse": round(float(e[f, c]), 5)} for c in keep]
    idx = torch.tensor(rows)
    owners = [owners[r] for r in rows]
    pose, transl, e = _refine(prob, v0, j0, pose[idx], transl[idx], owners, s.search_iterations,
                              "body fit: search", progress)
    owners_t = np.asarray(owners)
    rows_of = [np.nonzero(owners_t == f)[0] for f in range(F)]
    turn = s.w_turn if s.ordered else 0.0
    chosen_pose, chosen_transl, chosen_info = [], [], []
    for best in _sequence_choice(e, pose[:, 0], rows_of, turn):
        chosen_pose.append(pose[best])
        chosen_transl.append(transl[best])
        chosen_info.append(infos[best] | {"search_energy": round(float(e[best]), 6)})
    return torch.stack(chosen_pose), torch.stack(chosen_transl), chosen_info


def _sequence_choice(energy: Tensor, root: Tensor, rows_of: list[np.ndarray], w_turn: float) -> list[int]:
    """One candidate row per frame minimising Σ energy + w_turn Σ angle(root_f, root_f+1)² (Viterbi over
    the frames' candidates; ``root`` (R, 3) axis-angle per row). With ``w_turn`` 0, each frame's best."""
    if w_turn <= 0 or len(rows_of) < 2:
        return [int(r[int(torch.argmin(energy[r]))]) for r in rows_of]
    R = axis_angle_to_matrix(root.to(torch.float64))
    cost = energy[rows_of[0]].to(torch.float64)
    back = []
    for prev, cur in zip(rows_of[:-1], rows_of[1:], strict=True):
        rel = R[prev][:, None].transpose(-1, -2) @ R[cur][None]  # (P, C, 3, 3)
        cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
        total = cost[:, None] + w_turn * torch.arccos(cos) ** 2  # (P, C)
        cost, arg = total.min(0)
        cost = cost + energy[cur].to(torch.float64)
        back.append(arg)
    k = int(torch.argmin(cost))
    path = [k]
    for arg in reversed(back):
        k = int(arg[k])
        path.append(k)
    path.reverse()
    return [int(r[k]) for r, k in zip(rows_of, path, strict=True)]


# Directions (body frame: +X left, +Y up, +Z front) tried for each limb's first bone; ``s`` is +1 on the
# left side and −1 on the right.
_ARM_DIRECTIONS = ((0, -1, 0), ("s0.7", -0.7, 0), ("s", 0, 0), ("s0.7", 0.7, 0), (0, 1, 0), (0, 0.6, 0.8), (0, 0, 1),
                   (0, -0.7, 0.7), ("-s0.5", -0.4, 0.75), (0, -0.8, -0.6))
_FOREARM_DIRECTIONS = ((0, 0, 1), (0, 1, 0))
_LEG_DIRECTIONS = ((0, -1, 0), (0, 0, 1), (0, -0.7, 0.7), (0, -0.9, -0.45), ("s0.5", -0.87, 0))
_LIMBS = (("left_shoulder", "left_elbow", _ARM_DIRECTIONS, 1.0, "left_collar"),
          ("right_shoulder", "right_elbow", _ARM_DIRECTIONS, -1.0, "right_collar"),
          ("left_hip", "left_knee", _LEG_DIRECTIONS, 1.0, "left_hip"),
          ("right_hip", "right_knee", _LEG_DIRECTIONS, -1.0, "right_hip"))
"""(first joint, its child, trial directions, side, the joint from which a trial resets the chain)."""


def _direction(spec: tuple, side: float) -> Tensor:
    def val(c):
        if isinstance(c, str):  # "s", "s0.7", "-s0.5": the side's sign times the number
            sign = -1.0 if c.startswith("-") else 1.0
            c = c.lstrip("-")
            return sign * side * (float(c[1:]) if len(c) > 1 else 1.0)
        return float(c)
    d = torch.tensor([val(c) for c in spec], dtype=torch.float64)
    return d / d.norm()


def _descendants(parents: list[int], j: int) -> list[int]:
    out = [j]
    for k in range(j + 1, len(parents)):  # parents precede children
        if parents[k] in out:
            out.append(k)
    return out


def _limb_trials(template, pose: Tensor, joints: Tensor) -> tuple[Tensor, list[tuple[int, list[int]]], list[str]]:
    """Each frame's pose with one limb at a time pointed along each of its trial directions (its lower
    joints straightened, an arm's elbow also bent forward or up): (F, T, J, 3) with trial 0 the pose
    itself, per trial (limb, the joints it sets), and the limbs' first joints' names."""
    names, parents = list(template.joint_names), [int(q) for q in template.parents]
    limbs = [(names.index(a), names.index(b), dirs, side, names.index(r) if r in names else names.index(a))
             for a, b, dirs, side, r in _LIMBS if a in names and b in names]
    trials, owners = [pose], [(-1, [])]
    for li, (j, child, dirs, side, reset) in enumerate(limbs):
        chain = _descendants(parents, reset)
        base = pose.clone()
        base[:, chain] = 0.0
        G = forward_kinematics(base, joints, template.parents).G[..., :3, :3]  # (F, J, 3, 3) world rotations
        Gp = G[:, parents[j]]
        d = Gp @ (joints[child] - joints[j])
        lower = parents.index(child) if child in parents else -1  # the child's own child (wrist, ankle)
        for spec in dirs:
            target = G[:, 0] @ _direction(spec, side)  # (F, 3) in the world, turned with the body
            W = rotation_between(d, target)
            t = base.clone()
            t[:, j] = matrix_to_axis_angle(Gp.transpose(-1, -2) @ W @ Gp)
            trials.append(t)
            owners.append((li, chain))
            if lower < 0 or dirs is not _ARM_DIRECTIONS:
                continue
            Gc = forward_kinematics(t, joints, template.parents).G[:, child, :3, :3]
            fore = Gc @ (joints[lower] - joints[child])
            for bent in _FOREARM_DIRECTIONS:  # the elbow bent as well: the forearm forward or up
                Wf = rotation_between(fore, G[:, 0] @ _direction(bent, side))
                tb = t.clone()
                tb[:, child] = matrix_to_axis_angle(Gc.transpose(-1, -2) @ Wf @ Gc)
                trials.append(tb)
                owners.append((li, chain))
    return torch.stack(trials, 1), owners, [names[j] for j, *_ in limbs]


def _limb_search(coarse: _Problem, v0: Tensor, j0: Tensor, pose: Tensor, transl: Tensor, steps: int,
                 progress: bool) -> tuple[Tensor, list[dict]]:
    """Each limb of each frame tried along every trial direction (others as they are), refined briefly
    on the coarse problem; each limb keeps its lowest-energy trial. Limbs start near where they are,
    not where the rest pose happened to leave them."""
    F = len(pose)
    trials, owners, names = _limb_trials(coarse.space.template, pose, j0)
    T = trials.shape[1]
    frames = [f for f in range(F) for _ in range(T)]
    tp, _, e = _refine(coarse, v0, j0, trials.reshape(F * T, *pose.shape[1:]), transl.repeat_interleave(T, 0),
                       frames, steps, "body fit: limbs", progress)
    tp, e = tp.reshape(F, T, *pose.shape[1:]), e.reshape(F, T)
    out = pose.clone()
    chosen = [dict() for _ in range(F)]
    limbs = sorted({li for li, _ in owners if li >= 0})
    for li in limbs:
        idx = [0] + [t for t, (lj, _) in enumerate(owners) if lj == li]
        chain = owners[idx[1]][1]
        best = torch.tensor(idx)[torch.argmin(e[:, idx], dim=1)]  # (F,)
        for f in range(F):
            b = int(best[f])
            if b:
                out[f, chain] = tp[f, b, chain]
            chosen[f][names[li]] = 0 if b == 0 else idx.index(b)
    return out, chosen


def fit_body(space: ShapeSpace, scans: list[FitScan], settings: BodyFitSettings = DEFAULT_BODY_FIT, *,
             progress: bool = False) -> BodyFit:
    """Fit one shape of ``space`` and a pose + translation per scan (see the module docstring).

    Args:
        space: the body's shape space (its template's rest pose is pose 0).
        scans: the frames, in sequence order when ``settings.ordered``; Y up, metres.
        settings: the objective's weights and the optimiser's steps.
        progress: show progress bars.

    Returns:
        The fit with its per-frame residuals.
    """
    s = settings.validate()
    if not scans:
        raise ConfigError("body fit: no scans")
    t0 = time.perf_counter()
    torch.manual_seed(s.seed)
    prob = _Problem(space, scans, s)
    u0 = space.initial()
    with torch.no_grad():
        v0, j0 = space.rest(u0)
    t = space.template
    starts = [("rest", torch.zeros(t.num_joints, 3, dtype=torch.float64))]
    if float(t.tpose.abs().max()) > 1e-6:
        starts.append(("T-pose", t.tpose.to(torch.float64)))
    coarse = _Problem(space, scans, replace(s, scan_points=min(s.scan_points, s.search_points),
                                            body_points=min(s.body_points, s.search_points)))
    pose0, transl0, info = _search(prob, coarse, v0, j0, starts, progress)
    if s.limb_iterations:
        pose0, limbs = _limb_search(coarse, v0, j0, pose0, transl0, s.limb_iterations, progress)
        info = [i | {"limb_trial": lb} for i, lb in zip(info, limbs, strict=True)]

    u = u0.clone().requires_grad_(space.dim > 0)
    pose = pose0.clone().requires_grad_(True)
    transl = transl0.clone().requires_grad_(True)
    params = [(pose, s.lr_pose), (transl, s.lr_transl)] + ([(u, s.lr_shape)] if space.dim else [])
    opt, sched = _adam(params, s.iterations)
    frames = list(range(len(scans)))
    history = []
    bar = tqdm(range(s.iterations), desc="body fit: shape + poses", file=sys.stderr, disable=not progress)
    for i in bar:
        opt.zero_grad()
        v_rest, j_rest = space.rest(u)
        e, _ = prob.energy(v_rest, j_rest, pose, transl, frames, _sigma(s, i, s.iterations),
                           _outside_ramp(i, s.iterations))
        loss = e.mean()
        if s.ordered and len(scans) > 1:
            loss = loss + s.w_smooth * ((pose[1:, 1:] - pose[:-1, 1:]) ** 2).sum((1, 2)).mean()
        if space.dim:
            loss = loss + s.w_shape * space.prior(u)
            if s.height_m is not None:
                loss = loss + s.w_height * (body_height(v_rest) - s.height_m) ** 2
        loss.backward()
        opt.step()
        sched.step()
        history.append(float(loss.detach()))
        bar.set_postfix_str(f"{history[-1]:.4g}")
    fit = _finish(prob, u.detach(), pose.detach(), transl.detach(), info, history)
    fit.seconds = time.perf_counter() - t0
    return fit


def _finish(prob: _Problem, u: Tensor, pose: Tensor, transl: Tensor, info: list[dict],
            history: list[float]) -> BodyFit:
    """Residuals of the fitted bodies against the whole scans."""
    space = prob.space
    with torch.no_grad():
        v_rest, j_rest = space.rest(u)
        kin = forward_kinematics(pose, j_rest, prob.parents, transl)
        verts = skin_points(v_rest, space.template.weights.to(torch.float64), kin.A).numpy()
    s2b, b2s, out = [], [], []
    for f, sc in enumerate(prob.full):
        d, i = prob.trees[f].query(verts[f])
        signed = ((verts[f] - sc.points[i]) * sc.normals[i]).sum(1)
        b2s.append(1e3 * float(d.mean()))
        out.append(float((signed > OUTSIDE_MM / 1e3).mean()))
        s2b.append(1e3 * float(KDTree(verts[f]).query(sc.points)[0].mean()))
    return BodyFit(shape=u, poses=pose, transl=transl, scan_to_body_mm=np.asarray(s2b),
                   body_to_scan_mm=np.asarray(b2s), outside_share=np.asarray(out), start=info, history=history)
