"""Pose-dependent garment deformation that plain LBS cannot produce.

A :class:`Deformer` runs a list of steps over all garments of an outfit for one frame; each step maps
the garments' current world vertices to new ones and sees the frame's :class:`FrameContext`. The
default steps, each a pure function of the current pose (history only through ``DeformOptions.lag``):

1. ``lbs_step``: LBS with the garment's weights (skirts already carry leg-smoothed weights, so a
   skirt's middle follows the mean of both legs and never splits).
2. ``hang_step`` (a): blend towards a position hanging from the pelvis, ``x_hang = A_root·a +
   (0, y − y_a, 0)`` with ``a = (x, y_a, z)`` the vertex's rest point at hip-joint height: rigid with
   the root joint at the hips, vertical offset along world −Y (gravity). The blend is
   ``hang_strength · min(hang / hang_full_at, 1)``: 0 at the hips, full from just below the crotch
   (cloth between the legs follows gravity; its shape over the legs comes from step 3).
3. ``drape_step`` (a): the hanging cloth drapes over the thighs like a curtain: in every horizontal
   slice, a hanging vertex is moved out (along its horizontal direction from the centroid of the
   garment's hanging vertices in that slice) to the convex hull of the thigh points *above* the slice and of the slice of the thighs' 3-D
   convex hull (plus ``drape_margin_m``), blended in with the vertex's ``hang``. Cloth resting on a raised or forward thigh falls vertically from it
   and spans the space between the legs (the thighs' hull holds every segment between two thigh
   points, so a skirt long enough never opens between the knees, even in a kneel);
   with the legs together the hull lies inside the skirt and nothing moves. Limit: only cloth below the
   hip joints drapes, so a knee raised well above the hips (more than ~4 cm; CMU 131_01 peaks at 3 cm)
   leaves the space just under it open.
4. ``fold_step`` (b): ridges around the limb near each bent joint (elbows, knees, hips, shoulders):
   a normal displacement ``a · min(θ/90°, 1.5) · g(|r|) · m · (0.3 + 0.7 max(0, r̂·u)) · (1 + cos(2πs/λ))/2``
   with θ the swing angle of the joint's child bone from its rest direction (twist ignored), r the
   rest offset from the joint, s its component along the bone, u the swing direction (cloth bunches
   on the inner side), g a Gaussian of radius ``fold_radius_m``, m the weight of the two bones meeting
   at the joint. Displacements are outwards only.
5. ``collision_step`` (c): vertices inside the posed body (generalized winding number > 1/2: a deep
   bend makes the skinned body self-intersect, so the nearest face alone cannot tell inside from
   outside) or within ``clearance_m`` of it move to the closest point of the body's outer surface (the
   faces not inside another body part) plus ``clearance_m`` along that face's normal; hanging skirt
   vertices are first marched away from the pelvis' vertical line (a raised thigh lifts the skirt
   instead of coming through). Push → smooth the correction over the garment (a pushed region drapes
   instead of denting) → push, a few rounds, and the last operation is an exact push.
   A physical cloth simulator would replace steps 2–5 (same signature).

# Deviation: bend angles are measured from the body's rest pose (anny's A-pose, in which the
garments are fitted and have no folds), not from the T-pose.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import igl
import numpy as np
import scipy.sparse as sp
import torch

from fite._util.checks import check_finite, check_shape
from fite.body.rotations import axis_angle_to_matrix
from fite.body.skinned_body import SkinnedBody
from fite.geometry.knn import KDTree
from fite.geometry.mesh import mesh_edges, vertex_normals
from fite.synth.garments import Outfit

__all__ = ["DeformOptions", "FrameContext", "Deformer", "default_steps", "pose_outfit", "pose_body_visible",
           "frame_context", "skin_points", "lbs_step", "hang_step", "drape_step", "fold_step", "collision_step", "FOLD_JOINTS", "bend_angles"]

FOLD_JOINTS = {  # joint -> child whose bone direction measures the bend
    "left_elbow": "left_wrist", "right_elbow": "right_wrist", "left_knee": "left_ankle",
    "right_knee": "right_ankle", "left_hip": "left_knee", "right_hip": "right_knee",
    "left_shoulder": "left_elbow", "right_shoulder": "right_elbow",
}


RADIAL_ITERATIONS = 8
DRAPE_SUPPORT_HIP_WEIGHT = 0.3  # thigh points (knee cap included): weight of a hip joint at least this
DRAPE_FULL_AT = 0.02  # hang at which a vertex drapes fully: just below the hip joints
HANG_RADIAL_MIN = 0.05  # vertices hanging at least this much are pushed radially, not to the closest point
COLLISION_ROUNDS = 3  # push → smooth rounds before the exact pushes
FINAL_PUSHES = 4  # at most this many exact pushes at the end (creases: see collision_step)
EXTERIOR_PROBE_M = 1e-4  # a face is on the body's outer surface when this far outside it is outside the body


@dataclass(frozen=True)
class DeformOptions:
    """Settings of the default deformation steps (see the module docstring)."""

    folds: bool = True
    fold_amplitude_m: float = 0.006
    """Ridge height at a 90° bend (grows linearly, capped at 1.5× for 135°)."""
    fold_wavelength_m: float = 0.035
    fold_radius_m: float = 0.07
    hang: bool = True
    hang_strength: float = 1.0
    """Share of the hanging position below ``hang_full_at``."""
    hang_full_at: float = 0.25
    """The hanging share ramps up from the hips (hang 0) to this hang (about a third of the way to the
    hem, just below the crotch) and stays full below: cloth between the legs follows gravity, not the
    thighs, so its shape comes from the drape over the thighs instead of a skewed LBS mix."""
    drape: bool = True
    drape_bin_m: float = 0.02
    """Height of the horizontal slices of :func:`drape_step`."""
    drape_margin_m: float = 0.006
    """Distance kept outside the thighs' convex hull."""
    collision: bool = True
    clearance_m: float = 0.002
    smooth_iterations: int = 6
    lag: float = 0.0
    """History (off by default): share of the previous frame's hanging vertices kept (damped lag)."""


@dataclass(frozen=True)
class FrameContext:
    """One frame's data shared by the steps.

    Attributes:
        body: the skinned body.
        A: (J, 4, 4) float64 bone transforms, rest → world (transl included).
        local: (J, 3, 3) float64 local joint rotations of the pose (relative to the rest pose).
        body_v: (V, 3) float64 posed body vertices, world; body_f: (F, 3) int64.
        options: the settings.
        previous: the previous frame's garment vertices (for ``lag``) or None.
    """

    body: SkinnedBody
    A: np.ndarray
    local: np.ndarray
    body_v: np.ndarray
    body_f: np.ndarray
    options: DeformOptions
    previous: Sequence[np.ndarray] | None = None


Step = Callable[[Outfit, list, FrameContext], list]


def skin_points(x: np.ndarray, w: np.ndarray, A: np.ndarray) -> np.ndarray:
    """LBS of rest points ``x`` (N, 3) with weights ``w`` (N, J) by bone transforms ``A`` (J, 4, 4)."""
    T = (w @ A.reshape(len(A), 16)).reshape(-1, 4, 4)  # (N, 4, 4)
    return np.einsum("nij,nj->ni", T[:, :3, :3], x) + T[:, :3, 3]


def _adjacency(f: np.ndarray, n: int) -> sp.csr_matrix:
    """Row-normalised vertex adjacency (uniform Laplacian averaging)."""
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    A = A.tocsr()
    A.data[:] = 1.0
    deg = np.asarray(A.sum(1)).ravel()
    return sp.diags(1.0 / np.maximum(deg, 1)) @ A


def lbs_step(outfit: Outfit, xs: list, ctx: FrameContext) -> list:
    return [skin_points(g.vertices, g.weights, ctx.A) for g in outfit.garments]


def hang_step(outfit: Outfit, xs: list, ctx: FrameContext) -> list:
    opt = ctx.options
    if not opt.hang:
        return xs
    names = ctx.body.joint_names
    J = ctx.body.joints.detach().cpu().numpy()
    y_a = 0.5 * (J[names.index("left_hip"), 1] + J[names.index("right_hip"), 1])
    A_root = ctx.A[0]
    out = []
    for k, (g, x) in enumerate(zip(outfit.garments, xs, strict=True)):
        h = opt.hang_strength * np.clip(g.hang / opt.hang_full_at, 0, 1)
        if not h.any():
            out.append(x)
            continue
        a = g.vertices.copy()
        a[:, 1] = y_a
        x_hang = a @ A_root[:3, :3].T + A_root[:3, 3]
        x_hang[:, 1] += g.vertices[:, 1] - y_a  # gravity: the rest drop below the hips stays vertical
        x = x + h[:, None] * (x_hang - x)
        if opt.lag > 0 and ctx.previous is not None:
            x = x + (opt.lag * g.hang)[:, None] * (ctx.previous[k] - x)
        out.append(x)
    return out


def _hips_axis(ctx: FrameContext) -> np.ndarray:
    """(x, z) of the posed midpoint of the hip joints: the vertical line skirts hang around."""
    names = ctx.body.joint_names
    J = ctx.body.joints.detach().cpu().numpy().astype(np.float64)
    ids = [names.index("left_hip"), names.index("right_hip")]
    posed = np.einsum("jab,jb->ja", ctx.A[ids, :3, :3], J[ids]) + ctx.A[ids, :3, 3]
    return posed.mean(0)[[0, 2]]


def _hull_edges(points: np.ndarray) -> np.ndarray:
    """(E, 2, 3) edges of the 3-D convex hull of ``points`` (empty if degenerate)."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        tri = ConvexHull(points).simplices
    except (QhullError, ValueError):
        return np.zeros((0, 2, 3))
    return points[mesh_edges(tri)]


def _slice_edges(edges: np.ndarray, y: float) -> np.ndarray:
    """(K, 2) horizontal (x, z) points where the edges cross the plane at height y."""
    a, b = edges[:, 0], edges[:, 1]
    cross = (a[:, 1] - y) * (b[:, 1] - y) < 0
    a, b = a[cross], b[cross]
    t = (y - a[:, 1]) / (b[:, 1] - a[:, 1])
    return (a + t[:, None] * (b - a))[:, [0, 2]]


def _hull_equations(points: np.ndarray, origins: np.ndarray) -> np.ndarray | None:
    """Facet equations (n·x + d ≤ 0 inside) of the 2-D convex hull of ``points`` ∪ ``origins`` (K, 2);
    None if degenerate."""
    from scipy.spatial import ConvexHull, QhullError

    if len(points) < 3:
        return None
    try:
        return ConvexHull(np.vstack([points, origins])).equations
    except (QhullError, ValueError):
        return None


def _hull_exit(eq: np.ndarray | None, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Distance from each origin (N, 2), inside the hull, along its unit direction (N, 2) to the hull's
    boundary; 0 where the hull is degenerate."""
    if eq is None:
        return np.zeros(len(directions))
    nu = directions @ eq[:, :2].T  # (N, F)
    slack = np.maximum(-(origins @ eq[:, :2].T + eq[:, 2]), 0)  # (N, F) ≥ 0: origin inside
    t = np.where(nu > 1e-12, slack / np.maximum(nu, 1e-12), np.inf).min(1)
    return np.where(np.isfinite(t), t, 0.0)


def drape_step(outfit: Outfit, xs: list, ctx: FrameContext) -> list:
    """Hanging cloth falls vertically from the thighs (see the module docstring, step 3).

    Rays start at the centroid of the garment's own hanging vertices in the slice (interpolated in
    height), which lies inside the cloth's cross-section whatever the pelvis does; the hull radius is
    interpolated linearly in height between slice levels, so the curtain is continuous."""
    opt = ctx.options
    if not opt.drape or not any(g.hang.any() for g in outfit.garments):
        return xs
    names = ctx.body.joint_names
    w = ctx.body.weights.detach().cpu().numpy()
    hips = [names.index("left_hip"), names.index("right_hip")]
    thighs = ctx.body_v[(w[:, hips] >= DRAPE_SUPPORT_HIP_WEIGHT).any(1)]
    order = np.argsort(-thighs[:, 1])
    support, sy = thighs[order][:, [0, 2]], thighs[order, 1]
    edges = _hull_edges(thighs)
    slices: dict[int, np.ndarray] = {}

    def supports(k: int) -> np.ndarray:  # thigh points at or above level k and the thighs' hull there
        if k not in slices:
            y = k * opt.drape_bin_m
            slices[k] = np.vstack([support[: int(np.searchsorted(-sy, -y, side="right"))], _slice_edges(edges, y)])
        return slices[k]

    out = []
    for g, x in zip(outfit.garments, xs, strict=True):
        s = np.clip(g.hang / DRAPE_FULL_AT, 0, 1)
        ids = np.flatnonzero(s > 0)
        if not len(ids):
            out.append(x)
            continue
        x = x.copy()
        level = x[ids, 1] / opt.drape_bin_m
        k0 = np.floor(level).astype(np.int64)
        frac = level - k0
        ks = np.arange(k0.min() - 1, k0.max() + 3)
        count = np.bincount(k0 - ks[0], minlength=len(ks))
        have = count > 0
        centre = np.stack([np.interp(ks, ks[have], (np.bincount(k0 - ks[0], x[ids, c], len(ks)) / np.maximum(count, 1))[have])
                           for c in (0, 2)], 1)  # (K, 2) ring centroid per level
        i0 = k0 - ks[0]
        origin = (1 - frac)[:, None] * centre[i0] + frac[:, None] * centre[i0 + 1]
        d = x[ids][:, [0, 2]] - origin
        r = np.linalg.norm(d, axis=1)
        u = d / np.maximum(r, 1e-9)[:, None]
        R = np.zeros(len(ids))
        for k in np.unique(np.r_[k0, k0 + 1]):
            j = k - ks[0]
            eq = _hull_equations(supports(int(k)), centre[max(j - 1, 0): j + 2])
            for sel, wt in ((k0 == k, 1 - frac), (k0 + 1 == k, frac)):
                if sel.any():
                    R[sel] += wt[sel] * _hull_exit(eq, origin[sel], u[sel])
        grow = s[ids] * np.clip(R + opt.drape_margin_m - r, 0, None)
        x[ids[:, None], [0, 2]] += grow[:, None] * u
        out.append(x)
    return out


def bend_angles(body: SkinnedBody, local: np.ndarray) -> dict[str, tuple[float, np.ndarray]]:
    """Swing angle (radians) and unit swing direction (rest frame) of each FOLD_JOINTS joint."""
    J = body.joints.detach().cpu().numpy()
    out = {}
    for name, child in FOLD_JOINTS.items():
        if name not in body.joint_names or child not in body.joint_names:
            continue
        j, c = body.joint_names.index(name), body.joint_names.index(child)
        d = J[c] - J[j]
        d = d / np.linalg.norm(d)
        rd = local[j] @ d
        cos = float(np.clip(d @ rd, -1, 1))
        u = rd - cos * d
        out[name] = (float(np.arccos(cos)), u / max(np.linalg.norm(u), 1e-12))
    return out


def fold_step(outfit: Outfit, xs: list, ctx: FrameContext) -> list:
    opt = ctx.options
    if not opt.folds or opt.fold_amplitude_m <= 0:
        return xs
    body = ctx.body
    J = body.joints.detach().cpu().numpy()
    parents = body.parents.tolist()
    bends = bend_angles(body, ctx.local)
    out = []
    for g, x in zip(outfit.garments, xs, strict=True):
        delta = np.zeros(g.num_vertices)
        for name, (theta, u) in bends.items():
            if theta < 1e-3:
                continue
            j, c = body.joint_names.index(name), body.joint_names.index(FOLD_JOINTS[name])
            d = (J[c] - J[j]) / np.linalg.norm(J[c] - J[j])
            r = g.vertices - J[j]  # (G, 3) rest offsets
            s = r @ d
            radial = r - s[:, None] * d
            rn = radial / np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
            mask = g.weights[:, j] + g.weights[:, parents[j]]
            near = np.exp(-np.sum(r * r, 1) / (2 * opt.fold_radius_m ** 2))
            inner = 0.3 + 0.7 * np.clip(rn @ u, 0, None)
            ridge = 0.5 + 0.5 * np.cos(2 * np.pi * s / opt.fold_wavelength_m)
            delta += min(theta / (np.pi / 2), 1.5) * near * mask * inner * ridge
        out.append(x + (opt.fold_amplitude_m * delta)[:, None] * vertex_normals(x, g.faces, method="igl"))
    return out


def _exterior_faces(bv: np.ndarray, bf: np.ndarray, fn: np.ndarray) -> np.ndarray:
    """Faces on the outer boundary of the posed body's volume: a deep bend makes the skinned body
    self-intersect (a thigh pushed into the belly), and the faces of one part that lie inside the other
    (winding number ~1 just outside them) are not the body's surface: a point pushed out of them is
    still inside the body."""
    c = bv[bf].mean(1) + EXTERIOR_PROBE_M * fn
    return np.flatnonzero(igl.fast_winding_number(bv, bf, c) < 0.5)


def _push(X: np.ndarray, ctx: FrameContext, ext: tuple, clearance) -> tuple[np.ndarray, np.ndarray]:
    """Move the points inside the body (winding number > 1/2) or within ``clearance`` (a scalar or one
    per point) of its outer surface to the closest outer-surface point plus ``clearance`` along that
    face's normal."""
    ev, ef, efn = ext
    inside = igl.fast_winding_number(ctx.body_v, ctx.body_f, X) > 0.5
    d2, i, c = igl.point_mesh_squared_distance(X, ev, ef)
    clearance = np.broadcast_to(np.asarray(clearance, dtype=np.float64), (len(X),))
    bad = inside | (d2 < clearance * clearance)
    Y = X.copy()
    Y[bad] = c[bad] + clearance[bad, None] * efn[i[bad]]
    return Y, bad


def _outside_anchors(ctx: FrameContext, ext_faces: np.ndarray, clearance: float, X: np.ndarray) -> np.ndarray:
    """For each point of X, the nearest of the outer-surface body vertices offset by ``clearance``
    along their normals that lie outside the body (winding number < 1/2)."""
    bv, bf = ctx.body_v, ctx.body_f
    ids = np.unique(bf[ext_faces])
    P = bv[ids] + clearance * vertex_normals(bv, bf, method="igl")[ids]
    P = P[igl.fast_winding_number(bv, bf, P) < 0.5]
    _, j = KDTree(P).query(X, k=1)
    return P[j]


def _radial_push(X: np.ndarray, ctx: FrameContext, clearance: float) -> np.ndarray:
    """March hanging vertices horizontally away from the posed hips' vertical line until outside the
    body (signed distance from the nearest body vertex's tangent plane): a leg pushes a skirt outwards
    instead of sliding between its vertices."""
    bv = ctx.body_v
    bn = vertex_normals(bv, ctx.body_f, method="igl")
    tree = KDTree(bv)
    radial = np.zeros_like(X)
    radial[:, [0, 2]] = X[:, [0, 2]] - _hips_axis(ctx)
    radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
    X = X.copy()
    for _ in range(RADIAL_ITERATIONS):
        _, i = tree.query(X, k=1)
        s = np.sum((X - bv[i]) * bn[i], 1)
        step = np.clip(2 * clearance - s, 0, None)
        if not step.any():
            break
        X += step[:, None] * radial
    return X


def _smooth_correction(outfit: Outfit, X: np.ndarray, Y: np.ndarray, sizes: list, iterations: int) -> np.ndarray:
    """X plus the correction Y − X smoothed over each garment (pushed vertices keep their own
    correction where it is larger than their neighbours' mean): a pushed region drapes."""
    D = np.split(Y - X, np.cumsum(sizes)[:-1])
    out = []
    for g, d in zip(outfit.garments, D, strict=True):
        if iterations > 0 and np.any(d):
            M = _adjacency(g.faces, g.num_vertices)
            pinned = np.linalg.norm(d, axis=1) > 0
            for _ in range(iterations):
                avg = M @ d
                d = np.where(pinned[:, None] & (np.sum(d * d, 1) >= np.sum(avg * avg, 1))[:, None], d, avg)
        out.append(d)
    return X + np.concatenate(out)


def collision_step(outfit: Outfit, xs: list, ctx: FrameContext) -> list:
    opt = ctx.options
    if not opt.collision:
        return xs
    bv, bf = ctx.body_v, ctx.body_f
    fn = np.cross(bv[bf[:, 1]] - bv[bf[:, 0]], bv[bf[:, 2]] - bv[bf[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-15)
    keep = _exterior_faces(bv, bf, fn)
    ext = (bv, bf[keep], fn[keep])
    sizes = [len(x) for x in xs]
    X = np.concatenate(xs)
    Y, bad = _push(X, ctx, ext, opt.clearance_m)
    if not bad.any():
        return xs
    hanging = bad & (np.concatenate([g.hang for g in outfit.garments]) > HANG_RADIAL_MIN)
    if hanging.any():  # a skirt is pushed away from the pelvis' vertical line: it drapes over a thigh
        Y[hanging] = _push(_radial_push(X[hanging], ctx, opt.clearance_m), ctx, ext, opt.clearance_m)[0]
    # push → smooth → push: the smoothed correction drapes; the last operation is an exact push.
    for _ in range(COLLISION_ROUNDS):
        X = _smooth_correction(outfit, X, Y, sizes, opt.smooth_iterations)
        Y, bad = _push(X, ctx, ext, opt.clearance_m)
        if not bad.any():
            break
    # In a crease (where one body part meets another, e.g. the belly and a raised thigh) a push along
    # one side's normal can land inside the other side: push again from there (alternating pushes off
    # both sides converge into the crease's offset); a vertex still inside after that snaps to the
    # nearest body vertex offset by the clearance along its normal that is outside the body.
    for _ in range(FINAL_PUSHES - 1):
        Z, again = _push(Y, ctx, ext, opt.clearance_m)
        Y = Z
        if not again.any():
            break
    else:
        inside = np.flatnonzero(igl.fast_winding_number(bv, bf, Y) > 0.5)
        if len(inside):
            Y[inside] = _outside_anchors(ctx, keep, opt.clearance_m, Y[inside])
    return np.split(Y, np.cumsum(sizes)[:-1])


def default_steps() -> tuple[Step, ...]:
    return (lbs_step, hang_step, drape_step, fold_step, collision_step)


@dataclass(frozen=True)
class Deformer:
    """A list of steps run in order; replace steps (e.g. by a cloth simulator) with ``dataclasses.replace``."""

    steps: tuple[Step, ...] = dataclasses.field(default_factory=default_steps)

    def __call__(self, outfit: Outfit, ctx: FrameContext) -> list:
        xs: list = []
        for step in self.steps:
            xs = step(outfit, xs, ctx)
        return xs


def frame_context(body: SkinnedBody, pose, transl, options: DeformOptions, previous=None) -> FrameContext:
    """One frame's bone transforms and posed body (float64), the pose and translation checked."""
    pose = torch.as_tensor(np.asarray(pose.detach().cpu() if hasattr(pose, "detach") else pose, np.float64))
    check_shape("pose", pose, f"{body.num_joints} 3")
    check_finite("pose", pose)
    t = torch.zeros(3, dtype=torch.float64) if transl is None else torch.as_tensor(
        np.asarray(transl.detach().cpu() if hasattr(transl, "detach") else transl, np.float64)).reshape(3)
    check_finite("transl", t)
    kin = body.to(dtype=torch.float64).kinematics(pose, t)
    A = kin.A[0].detach().cpu().numpy()
    local = axis_angle_to_matrix(pose).detach().cpu().numpy()
    bv = skin_points(body.vertices.detach().cpu().numpy().astype(np.float64),
               body.weights.detach().cpu().numpy().astype(np.float64), A)
    return FrameContext(body, A, local, bv, body.faces.detach().cpu().numpy().astype(np.int64), options, previous)


def pose_outfit(outfit: Outfit, body: SkinnedBody, pose, transl=None, options: DeformOptions = DeformOptions(),
                *, deformer: Deformer | None = None, previous: Sequence[np.ndarray] | None = None) -> list:
    """Pose every garment of ``outfit`` on ``body``.

    Args:
        outfit: garments fitted on ``body``'s rest pose.
        body: the scan body (the AnnyBuild's ``body``).
        pose: (J, 3) axis-angle pose relative to the rest pose (torch or numpy).
        transl: (3,) translation or None.
        options: deformation settings.
        deformer: the step list (default :class:`Deformer`()).
        previous: last frame's garment vertices, only used when ``options.lag > 0``.

    Returns:
        One ``(v, faces)`` per garment: (G, 3) float64 world vertices, (Fg, 3) int64 faces.
    """
    ctx = frame_context(body, pose, transl, options, previous)
    xs = (deformer or Deformer())(outfit, ctx)
    return [(x, g.faces) for x, g in zip(xs, outfit.garments, strict=True)]


def pose_body_visible(outfit: Outfit, body: SkinnedBody, pose, transl=None) -> tuple[np.ndarray, np.ndarray]:
    """The posed body without the faces whose three vertices are all hidden under the outfit.

    Returns:
        v: (V, 3) float64 world vertices (all of them); faces: (F', 3) int64 visible faces.
    """
    ctx = frame_context(body, pose, transl, DeformOptions())
    hidden = np.zeros(body.num_vertices, dtype=bool)
    hidden[outfit.hidden_body_vertices] = True
    return ctx.body_v, ctx.body_f[~hidden[ctx.body_f].all(1)]
