"""Garments of the synthetic clothed-scan generator: embedded outfits and MakeHuman garments.

Every garment is fitted in the rest pose of the phenotype's body (canonical frame, metres) and skinned
with weights blended from its reference vertices on anny's ``makehuman`` topology (hm08, helper layers
included, same skeleton as the scan body).

Embedded outfits come from hm08's helper layers: ``tights`` is ``helper-tights`` pushed out along its
normals (so it stays at least ``offset_m`` from the body); ``skirt`` is the tights torso (above the
waist, sleeves included) plus ``helper-skirt`` cut at knee length (the hem ``KNEE_COVER_M`` below the knee joint, covering the knee cap); ``long-dress`` is the tights torso
plus the whole skirt layer (optionally flared). Hems stay open.

Skirt rule (MakeHuman garments, whose skirts bind to single-leg tights vertices): cut the garment
horizontally at 6, 8, …, 14 cm below the body's crotch (below the gusset of any shorts or trousers);
a cross-section loop that reaches past ±half a hip half-width on BOTH sides of the mid-plane encloses
both legs, i.e. is a skirt (trouser and legging legs give one loop per leg, each on one side; the
sportsuit leggings and the jeans are not skirts). A skirt shorter than 6 cm below the crotch is missed.
The skirt region is the connected part, below the hip joints, that contains such a ring. In a
skirt region the leg weights are mixed with their mirror image (share 0.5 at the body's mid-plane,
falling to 0 at ``SKIRT_MIX_HALF_WIDTH`` hip-widths, faded in from the hips to the crotch), ankle and
foot weights move to the knee, and ``hang`` ramps from 0 at the hip joints to 1 at the hem.
"""

from __future__ import annotations

import functools
import importlib.util
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import igl
import numpy as np

from fite.body.anny import AnnyBuild
from fite.errors import ConfigError, DataError
from fite.geometry.mesh import connected_components, submesh, vertex_normals
from fite.synth.mhclo import MhcloBinding, fit_binding, read_mhclo, read_obj_polygons

log = logging.getLogger(__name__)

__all__ = ["Garment", "Outfit", "EMBEDDED_OUTFITS", "embedded_outfit", "read_mhclo", "MhcloBinding",
           "mhclo_garment", "outfit_from_files", "make_outfit", "detect_skirt", "BodyLevels", "body_levels"]

EMBEDDED_OUTFITS = ("tights", "skirt", "long-dress")
HELPER_RANGES = {"helper-tights": (15328, 18002), "helper-skirt": (18002, 18722)}  # hm08, 0-based, end excl.
TIGHTS_OFFSET_M = 0.010
"""Tights clearance over the body: more than one Poisson cell of the cpu-small preset (depth 8 over a
~2 m cube ≈ 8 mm), so the scan's Poisson surface separates cloth from skin."""
KNEE_COVER_M = 0.06  # a knee-length skirt's hem sits this far below the knee joint (covers the knee cap)
LAYER_GAP_M = 0.004  # a skirt waistband sits this far outside the tights torso it covers
TORSO_OVERLAP_M = 0.04  # the tights torso reaches this far below the skirt's top (no gap at the waist)
HIDDEN_GAP_M = 0.04  # skin is hidden where cloth lies within this distance straight above it
HIDDEN_NORMAL_COS = 0.7  # ... and the cloth is along the skin normal (not past a hem or opening)
SKIRT_SLICE_DEPTHS_M = (0.06, 0.08, 0.10, 0.12, 0.14)  # below the crotch: under any shorts' gusset
SKIRT_SPAN = 0.5  # a skirt loop reaches past ± this many hip half-widths on both sides
SKIRT_MIX_HALF_WIDTH = 1.6  # in hip half-widths: mirror-weight mixing reaches 0 there
SKIRT_SUBDIVISIONS = 1
_LEGS = ("hip", "knee", "ankle", "foot")


@dataclass(frozen=True)
class Garment:
    """One garment mesh in the canonical frame, metres, rest pose of the body.

    Attributes:
        name: a label.
        vertices: (G, 3) float64 rest vertices.
        faces: (Fg, 3) int64 triangles, counter-clockwise seen from outside (normals away from the body).
        weights: (G, J) float64 skinning weights, rows summing to 1 (skirts: smoothed across the legs).
        hang: (G,) float64 in [0, 1]; 0 follows LBS, 1 hangs from the hips along gravity (skirt hems).
        leg_side: (G,) float64 in [−1, 1]: left-leg minus right-leg weight of the original binding.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    hang: np.ndarray
    leg_side: np.ndarray

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    def validate(self) -> Garment:
        G = self.num_vertices
        ok = (self.vertices.shape == (G, 3) and self.faces.ndim == 2 and self.faces.shape[1] == 3
              and self.weights.shape[0] == G and self.hang.shape == (G,) and self.leg_side.shape == (G,))
        if not ok:
            raise ValueError(f"garment {self.name!r}: inconsistent shapes v{self.vertices.shape} "
                             f"f{self.faces.shape} w{self.weights.shape} hang{self.hang.shape}")
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= G):
            raise ValueError(f"garment {self.name!r}: faces index outside [0, {G})")
        if not np.allclose(self.weights.sum(1), 1.0, atol=1e-6):
            raise ValueError(f"garment {self.name!r}: weight rows do not sum to 1")
        return self


@dataclass(frozen=True)
class Outfit:
    """Garments worn together, plus the body vertices they hide.

    Attributes:
        name: a label.
        garments: the garments (each posed and collided independently against the body).
        hidden_body_vertices: (K,) int64 sorted scan-body (not hm08) vertex ids under the clothes.
    """

    name: str
    garments: tuple[Garment, ...]
    hidden_body_vertices: np.ndarray


@dataclass(frozen=True)
class BodyLevels:
    """Reference heights (rest pose, metres) and the hip half-width of a body."""

    hip_y: float
    crotch_y: float
    knee_y: float
    ankle_y: float
    hip_half_width: float


def body_levels(build: AnnyBuild) -> BodyLevels:
    """Heights of the hip, knee and ankle joints, the crotch (lowest body point on the mid-plane between
    the knees and the hips) and half the hip-joint spacing."""
    body = build.body
    J = body.joints.detach().cpu().numpy()
    idx = {n: body.joint_index(n) for n in ("left_hip", "right_hip", "left_knee", "left_ankle")}
    v = body.vertices.detach().cpu().numpy()
    hip_y, knee_y = float(J[idx["left_hip"], 1]), float(J[idx["left_knee"], 1])
    mid = (np.abs(v[:, 0]) < 0.01) & (v[:, 1] < hip_y) & (v[:, 1] > knee_y)
    crotch_y = float(v[mid, 1].min()) if mid.any() else 0.5 * (hip_y + knee_y)
    half = 0.5 * float(abs(J[idx["left_hip"], 0] - J[idx["right_hip"], 0]))
    return BodyLevels(hip_y, crotch_y, knee_y, float(J[idx["left_ankle"], 1]), half)


# ----------------------------------------------------------------------------------------- helpers
@functools.lru_cache(maxsize=1)
def _helper_quads() -> dict[str, np.ndarray]:
    """0-based hm08 quads of the helper groups in anny's base.obj (read once per process)."""
    spec = importlib.util.find_spec("anny")
    if spec is None or not spec.submodule_search_locations:
        raise DataError("embedded outfits need the 'anny' package (pip install anny) for its helper layers")
    path = Path(list(spec.submodule_search_locations)[0]) / "data" / "mpfb2" / "3dobjs" / "base.obj"
    group, quads = None, {k: [] for k in HELPER_RANGES}
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            if line.startswith("g "):
                group = line.split()[1]
            elif group in quads and line.startswith("f "):
                quads[group].append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
    out = {k: np.asarray(q, dtype=np.int64) for k, q in quads.items()}
    for k, (lo, hi) in HELPER_RANGES.items():
        if len(out[k]) == 0 or out[k].min() < lo or out[k].max() >= hi:
            raise DataError(f"{path}: group {k!r} missing or outside hm08 vertices [{lo}, {hi})")
    return out


def _numpy(t) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float64) if hasattr(t, "detach") else np.asarray(t, np.float64)


def _orient_outward(v: np.ndarray, f: np.ndarray, body_v: np.ndarray, body_f: np.ndarray) -> np.ndarray:
    """Flip ``f`` if its normals point into the body on average."""
    _, _, c = igl.point_mesh_squared_distance(v, body_v, body_f)
    d = v - c
    score = np.sum(vertex_normals(v, f, method="igl") * d, 1) / np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    return f if score.mean() >= 0 else f[:, ::-1].copy()


def _signed_distance(q: np.ndarray, body_v: np.ndarray, body_f: np.ndarray):
    s, i, c, _ = igl.signed_distance(q, body_v, body_f, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    return s, i, c


def _push_out(v: np.ndarray, f: np.ndarray, body_v, body_f, offset_m: float, *, uniform: bool) -> np.ndarray:
    """Move vertices along their normals so that each is at least ``offset_m`` outside the body
    (``uniform``: first by ``offset_m`` everywhere, as a layer thickness; then top up)."""
    v = v + offset_m * vertex_normals(v, f, method="igl") if uniform else v.copy()
    for _ in range(3):
        s, _, _ = _signed_distance(v, body_v, body_f)
        short = offset_m + 1e-4 - s
        if short.max() <= 0:
            break
        n = vertex_normals(v, f, method="igl")
        v = v + np.clip(short, 0, None)[:, None] * n
    return v


def _joint_ids(build: AnnyBuild, side: str) -> list[int]:
    return [build.body.joint_index(f"{side}_{b}") for b in _LEGS]


def _mirror_permutation(names: tuple[str, ...]) -> np.ndarray:
    perm = np.arange(len(names))
    for j, n in enumerate(names):
        for a, b in (("left_", "right_"), ("right_", "left_")):
            if n.startswith(a) and n.replace(a, b, 1) in names:
                perm[j] = names.index(n.replace(a, b, 1))
    return perm


def leg_side_of(weights: np.ndarray, build: AnnyBuild) -> np.ndarray:
    """(N,) left-leg minus right-leg weight of (N, J) weight rows."""
    return weights[:, _joint_ids(build, "left")].sum(1) - weights[:, _joint_ids(build, "right")].sum(1)


def skirt_fields(v: np.ndarray, w: np.ndarray, region: np.ndarray, build: AnnyBuild,
                 levels: BodyLevels) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed weights and ``hang`` for the skirt vertices ``region`` (see the module docstring).

    Returns:
        weights: (G, J) float64 rows summing to 1; hang: (G,) float64 in [0, 1].
    """
    w = w.copy()
    hang = np.zeros(len(v))
    if not region.any():
        return w, hang
    names = build.body.joint_names
    r = np.flatnonzero(region)
    wr = w[r]
    for side in ("left", "right"):  # a skirt does not follow the shins and feet
        knee = names.index(f"{side}_knee")
        for j in (names.index(f"{side}_ankle"), names.index(f"{side}_foot")):
            wr[:, knee] += wr[:, j]
            wr[:, j] = 0.0
    depth = np.clip((levels.hip_y - v[r, 1]) / max(levels.hip_y - levels.crotch_y, 1e-3), 0, 1)
    across = np.clip(1 - np.abs(v[r, 0]) / (SKIRT_MIX_HALF_WIDTH * levels.hip_half_width), 0, 1)
    m = (0.5 * across * depth)[:, None]
    w[r] = (1 - m) * wr + m * wr[:, _mirror_permutation(names)]
    hem = v[r, 1].min()
    t = np.clip((levels.hip_y - v[r, 1]) / max(levels.hip_y - hem, 1e-3), 0, 1)
    hang[r] = t * t * (3 - 2 * t)  # smoothstep: 0 at the hips, 1 at the hem
    return w, hang


def hidden_by_cloth(build: AnnyBuild, garments) -> np.ndarray:
    """Body vertices with cloth within HIDDEN_GAP_M straight outside them (along the skin normal)."""
    bv, bf = _numpy(build.body.vertices), build.body.faces.detach().cpu().numpy()
    n = vertex_normals(bv, bf, method="igl")
    hidden = np.zeros(len(bv), dtype=bool)
    for g in garments:
        d2, _, c = igl.point_mesh_squared_distance(bv, g.vertices, g.faces)
        d = np.sqrt(d2)
        along = np.sum((c - bv) * n, 1)
        hidden |= (d < HIDDEN_GAP_M) & (along >= HIDDEN_NORMAL_COS * d)
    return np.flatnonzero(hidden).astype(np.int64)


# ----------------------------------------------------------------------------------------- embedded
def _layer(build: AnnyBuild, group: str):
    quads = _helper_quads()[group]
    tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    mv, mw = _numpy(build.makehuman.vertices), _numpy(build.makehuman.weights)
    lo, hi = HELPER_RANGES[group]
    v, f, w = submesh(mv[lo:hi], tri - lo, np.ones(len(tri), bool), mw[lo:hi])
    return v, f, w / w.sum(1, keepdims=True)


def _garment(name, v, f, w, hang, build) -> Garment:
    return Garment(name, v, f.astype(np.int64), w, hang, np.clip(leg_side_of(w, build), -1, 1)).validate()


def embedded_outfit(name: str, build: AnnyBuild, *, offset_m: float = TIGHTS_OFFSET_M,
                    skirt_cut: str | None = None, flare: float = 0.0) -> Outfit:
    """One of EMBEDDED_OUTFITS built from hm08's helper layers on ``build``'s rest body.

    Args:
        name: ``tights``, ``skirt`` or ``long-dress``.
        build: the Anny build (rest positions and weights of the helper layers).
        offset_m: minimum clearance of the tights over the skin (and layer thickness pushed out).
        skirt_cut: ``knee`` or ``none``; default ``knee`` for ``skirt`` and ``none`` for ``long-dress``.
        flare: extra widening of the skirt at its hem, as a fraction of its rest radius (0 = as shipped).

    Raises:
        ConfigError: an unknown name or option.
    """
    if name not in EMBEDDED_OUTFITS:
        raise ConfigError(f"outfit {name!r} is unknown; expected one of {', '.join(EMBEDDED_OUTFITS)} "
                          "or a path to a .mhclo file")
    if not (0 <= offset_m < 0.1 and 0 <= flare <= 2):
        raise ConfigError(f"outfit {name!r}: offset_m={offset_m}, flare={flare}; expected 0 ≤ offset_m < 0.1 "
                          "and 0 ≤ flare ≤ 2")
    bv, bf = _numpy(build.body.vertices), build.body.faces.detach().cpu().numpy()
    levels = body_levels(build)
    tv, tf, tw = _layer(build, "helper-tights")
    tf = _orient_outward(tv, tf, bv, bf)
    tv = _push_out(tv, tf, bv, bf, offset_m, uniform=True)
    if name == "tights":
        garments = (_garment("tights", tv, tf, tw, np.zeros(len(tv)), build),)
        return Outfit(name, garments, hidden_by_cloth(build, garments))
    cut = skirt_cut or ("knee" if name == "skirt" else "none")
    if cut not in ("knee", "none"):
        raise ConfigError(f"outfit {name!r}: skirt_cut {cut!r}; expected 'knee' or 'none'")
    sv, sf, sw = _layer(build, "helper-skirt")
    sf = _orient_outward(sv, sf, bv, bf)
    # Midpoint subdivision (linear, so weights interpolate exactly): 36 vertices per ring are too few
    # for the collision step to keep the knees from poking between them.
    up, sf = igl.upsample(np.hstack([sv, sw]), sf, SKIRT_SUBDIVISIONS)
    sv, sw = up[:, :3], up[:, 3:]
    if cut == "knee":  # keep the faces reaching above the hem line, then flatten the hem onto it
        hem_y = levels.knee_y - KNEE_COVER_M
        sv, sf, sw = submesh(sv, sf, sv[sf, 1].max(1) > hem_y + 1e-6, sw)
        sv[:, 1] = np.maximum(sv[:, 1], hem_y)
    if flare > 0:
        t = np.clip((levels.hip_y - sv[:, 1]) / max(levels.hip_y - sv[:, 1].min(), 1e-3), 0, 1)
        sv = sv.copy()
        axis = _numpy(build.body.joints)[0, [0, 2]]  # the pelvis joint's vertical line
        sv[:, [0, 2]] = axis + (sv[:, [0, 2]] - axis) * (1 + flare * t[:, None] ** 2)
    sv = _push_out(sv, sf, bv, bf, offset_m + LAYER_GAP_M, uniform=False)
    sw, hang = skirt_fields(sv, sw, np.ones(len(sv), bool), build, levels)
    top = sv[:, 1].max()
    keep = tv[tf, 1].min(1) >= top - TORSO_OVERLAP_M
    torso = submesh(tv, tf, keep, tw)
    garments = (_garment("tights-torso", *torso, np.zeros(len(torso[0])), build),
                _garment("skirt" if cut == "knee" else "long-skirt", sv, sf, sw, hang, build))
    return Outfit(name, garments, hidden_by_cloth(build, garments))


# ----------------------------------------------------------------------------------------- MakeHuman
def _slice_loops(v: np.ndarray, f: np.ndarray, h: float) -> list[tuple[np.ndarray, float, float]]:
    """Loops of the cross-section at height ``h``: (faces, min x, max x) per connected ring of faces
    that cross the plane (faces joined through shared edges that cross it)."""
    fi = np.flatnonzero((v[f, 1].min(1) < h) & (v[f, 1].max(1) >= h))
    if len(fi) == 0:
        return []
    e = np.sort(np.concatenate([f[fi][:, [0, 1]], f[fi][:, [1, 2]], f[fi][:, [2, 0]]]), 1)
    owner = np.tile(np.arange(len(fi)), 3)
    crosses = (v[e[:, 0], 1] < h) != (v[e[:, 1], 1] < h)
    e, owner = e[crosses], owner[crosses]
    key = e[:, 0] * len(v) + e[:, 1]
    order = np.argsort(key, kind="stable")
    key, owner, e = key[order], owner[order], e[order]
    same = np.flatnonzero(key[1:] == key[:-1])
    n, lab = connected_components(len(fi), np.stack([owner[same], owner[same + 1]], 1))
    t = (h - v[e[:, 0], 1]) / (v[e[:, 1], 1] - v[e[:, 0], 1])
    x = v[e[:, 0], 0] + t * (v[e[:, 1], 0] - v[e[:, 0], 0])  # (E,) crossing points' x
    return [(fi[lab == c], float(x[lab[owner] == c].min()), float(x[lab[owner] == c].max()))
            for c in range(n) if (lab[owner] == c).any()]


def detect_skirt(v: np.ndarray, f: np.ndarray, levels: BodyLevels) -> np.ndarray:
    """(G,) bool skirt region of a garment by the rule in the module docstring."""
    half = SKIRT_SPAN * levels.hip_half_width
    seeds = [fl for h in levels.crotch_y - np.asarray(SKIRT_SLICE_DEPTHS_M)
             for fl, x0, x1 in _slice_loops(v, f, h) if x0 < -half and x1 > half]
    if not seeds:
        return np.zeros(len(v), dtype=bool)
    under_hips = v[:, 1] < levels.hip_y
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    ok = under_hips[e[:, 0]] & under_hips[e[:, 1]]
    lab = connected_components(len(v), e[ok])[1]
    seed_v = np.unique(f[np.concatenate(seeds)])
    seed_v = seed_v[under_hips[seed_v]]
    return under_hips & np.isin(lab, np.unique(lab[seed_v]))


def mhclo_garment(mhclo_path: str | os.PathLike, build: AnnyBuild) -> tuple[Garment, np.ndarray]:
    """Fit a MakeHuman garment on ``build``'s rest makehuman mesh and skin it.

    Returns:
        garment: vertices Σ w_k v[i_k] + scaled offset (fitted in decimetres, then × 0.1), weights the
            same barycentric blend of the reference vertices' weights (skirts smoothed, see module doc).
        hidden: (K,) int64 body vertices whose hm08 vertex is in ``delete_verts``.

    Raises:
        DataError: malformed files, or a garment mesh whose vertex count differs from the binding's.
    """
    binding = read_mhclo(mhclo_path)
    obj_v, f = read_obj_polygons(binding.obj_path)
    if len(obj_v) != binding.num_vertices:
        raise DataError(f"{binding.obj_path}: has {len(obj_v)} vertices; {binding.path} binds "
                        f"{binding.num_vertices}")
    mv, mw = _numpy(build.makehuman.vertices), _numpy(build.makehuman.weights)
    v = fit_binding(binding, mv * 10.0) * 0.1  # MakeHuman units (dm) → metres
    w = np.einsum("gk,gkj->gj", binding.bary, mw[binding.refs])
    w = np.clip(w, 0, None)
    w /= w.sum(1, keepdims=True)
    bv, bf = _numpy(build.body.vertices), build.body.faces.detach().cpu().numpy()
    f = _orient_outward(v, f, bv, bf)
    levels = body_levels(build)
    side = np.clip(leg_side_of(w, build), -1, 1)
    region = detect_skirt(v, f, levels)
    if region.any():
        log.info("%s: %d skirt vertices hang from the hips", binding.name, int(region.sum()))
    w, hang = skirt_fields(v, w, region, build, levels)
    garment = Garment(binding.name, v, f, w, hang, side).validate()
    b2m = build.body_to_makehuman.detach().cpu().numpy()
    hidden = np.flatnonzero(np.isin(b2m, binding.delete_verts)).astype(np.int64)
    return garment, hidden


def outfit_from_files(paths, build: AnnyBuild, *, name: str | None = None) -> Outfit:
    """An outfit of one or more ``.mhclo`` garments; hidden body vertices are the union."""
    paths = [Path(p) for p in paths]
    if not paths:
        raise ConfigError("outfit: expected at least one .mhclo file")
    fitted = [mhclo_garment(p, build) for p in paths]
    hidden = np.unique(np.concatenate([h for _, h in fitted])).astype(np.int64)
    return Outfit(name or "+".join(g.name for g, _ in fitted), tuple(g for g, _ in fitted), hidden)


def make_outfit(spec: str, build: AnnyBuild, **options) -> Outfit:
    """``tights`` | ``skirt`` | ``long-dress`` (options go to :func:`embedded_outfit`) or a ``.mhclo``
    path (several joined by commas)."""
    if spec in EMBEDDED_OUTFITS:
        return embedded_outfit(spec, build, **options)
    parts = [p for p in str(spec).split(",") if p]
    if parts and all(p.endswith(".mhclo") or Path(p).is_file() for p in parts):
        return outfit_from_files(parts, build)
    raise ConfigError(f"outfit {spec!r} is unknown; expected one of {', '.join(EMBEDDED_OUTFITS)} "
                      "or a path to a .mhclo file")
