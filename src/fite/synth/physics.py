"""Physically simulated garments: the loose part of each garment as cloth on the moving body.

A garment's vertices split in two: **pinned** ones (``hang`` ≤ ``pin_hang``: waistbands, bodices,
tights; they follow LBS of the garment's binding, as a tight garment does) and **free** ones, which
newton's VBD solver (NVIDIA Warp) simulates with gravity, stretch/shear/bending stiffness of a named
fabric and self-contact. The body is a kinematic cloth mesh in the same model: the part of it within
``reach_m`` of a free vertex at rest, decimated, LBS-posed per frame and linearly interpolated per
substep, so cloth-body contact is VBD's vertex-triangle / edge-edge self-contact
(``../shared/docs/cloth-sim.md``). That contact is one-sided by proximity, so after every substep free
particles found inside the full-resolution body are projected out of it (:func:`project_outside`).

A sequence starts from the rest pose, in which every garment is fitted outside the body, blends to
the first frame over ``preroll_s`` (rotations scaled along their axis: the exact slerp from the rest
pose), holds it for ``settle_s`` and then plays the motion frame by frame; the settling frames are
discarded, the dynamics carry over from frame to frame. The simulation runs in a frame that translates
with the root: a walk's 1.5 m/s would otherwise exceed VBD's per-substep displacement bound and leave
the cloth behind. At every output frame the frame's velocity changes and the free particles' velocities
change by the opposite amount, so the cloth keeps its world velocity (Galilean, exact for the root's
piecewise-linear path; the root's rotation stays in the simulation). Garments without free vertices (tights) are
left to the procedural deformation. Warp's CPU backend is single-threaded: :func:`fite.synth.generate_subject`
runs one sequence per worker.

The engine is optional (``pip install fite[physics]``: newton and warp-lang, ~480 MB).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from fite.errors import ConfigError
from fite.geometry.mesh import edge_counts, mesh_edges
from fite.synth.deform import DeformOptions, frame_context, skin_points
from fite.synth.garments import Outfit

__all__ = ["Fabric", "FABRICS", "PhysicsSettings", "SimulatedSequence", "simulate_sequence", "engine_versions",
           "free_vertices", "collider_vertices", "edge_stretch", "push_outside", "project_outside", "require_engine"]


@dataclass(frozen=True)
class Fabric:
    """Material of the simulated cloth (newton's per-triangle and per-edge constants).

    Attributes:
        density: areal mass, kg/m².
        stretch: ``tri_ke``, resistance to stretch (and ``tri_ka`` to area change).
        damping: ``tri_kd``, stretch damping.
        bending: ``edge_ke``, resistance to bending across an edge.
        bending_damping: ``edge_kd``.
    """

    density: float
    stretch: float
    damping: float
    bending: float
    bending_damping: float


FABRICS = {
    "cotton": Fabric(density=0.20, stretch=3.0e4, damping=1.0e-2, bending=5.0e-3, bending_damping=1.0e-3),
    "silk": Fabric(density=0.08, stretch=1.0e4, damping=1.0e-2, bending=5.0e-4, bending_damping=1.0e-4),
    "denim": Fabric(density=0.40, stretch=2.0e4, damping=1.0e-2, bending=5.0e-2, bending_damping=1.0e-3),
    "jersey": Fabric(density=0.25, stretch=3.0e3, damping=1.0e-2, bending=2.0e-3, bending_damping=1.0e-3),
}
"""Named fabrics: light/soft (silk), medium (cotton, the default), heavy/stiff (denim), stretchy
(jersey)."""


@dataclass(frozen=True)
class PhysicsSettings:
    """Settings of :func:`simulate_sequence` (see the module docstring)."""

    substeps: int = 10
    """Solver steps per output frame (1/30 s at 30 fps): 10 keep the body's motion per substep under the
    contact margin (1 m/s ÷ 300 Hz ≈ 3.3 mm)."""
    iterations: int = 10
    """VBD iterations per substep; 5 × 5 under-converges (cloth stretches through the body)."""
    fabric: str = "cotton"
    margin_m: float = 0.008
    """Contact distance kept between cloth and body (and cloth and cloth); at 5 mm a walking thigh
    tunnels through the skirt (docs/physics.md)."""
    gap_m: float = 0.006
    """Extra detection distance beyond the margin, so no contact is missed between detections. VBD bounds
    each substep's displacement by ~0.85 × (margin + gap) / 2: 5.9 mm, ~1.8 m/s at 10 substeps of 1/30 s,
    relative to the root (the simulation frame translates with it)."""
    preroll_s: float = 1.0
    settle_s: float = 0.5
    reach_m: float = 0.15
    """Body vertices farther than this from every free garment vertex at rest are left out of the collider."""
    collider_keep: float = 1.0
    """Fraction of the collider's faces kept for VBD's contact (quadric decimation; 1: all). 0.3 makes
    the long dress 2.4× cheaper, but the coarse mesh lies inside the body at convex parts, so without the
    body projection more cloth ends up inside (docs/physics.md)."""
    pin_hang: float = 0.0
    """Garment vertices whose ``hang`` is at most this follow LBS (0: everything above the hip joints)."""
    gravity: float = 9.81
    body_projection: str = "off"
    """After every substep, correct free particles inside the full-resolution body: ``closest`` moves
    them (and those within ``projection_m`` outside) to the closest body point plus ``projection_m`` and
    removes their velocity into the body (relative to the body's); ``sticky`` moves a particle that got
    inside back to where it was at the previous substep, carried along by the body surface it was
    closest to, with that surface's velocity (the ones within ``projection_m`` outside as ``closest``);
    ``off``: VBD's contact only. VBD's contact is one-sided by proximity and bounds each substep's
    displacement, so a fast raised knee passes through a skirt; ``closest`` keeps the CMU walk's cloth
    outside but tears it (cloth pinched between the thighs is pushed out on the far side;
    docs/physics.md)."""
    projection_m: float = 0.002
    projection_reach_m: float = 0.4
    """The projection uses the body within this distance of a free vertex at rest: far enough that no
    cloth reaches the part's open rim (a raised shin comes from 20-30 cm below a skirt's hem)."""

    def validate(self) -> PhysicsSettings:
        if self.substeps < 1 or self.iterations < 1:
            raise ConfigError(f"physics: substeps {self.substeps} and iterations {self.iterations}: expected ≥ 1")
        if self.fabric not in FABRICS:
            raise ConfigError(f"physics: fabric {self.fabric!r}: expected one of {', '.join(FABRICS)}")
        if self.body_projection not in ("off", "closest", "sticky"):
            raise ConfigError(f"physics: body_projection {self.body_projection!r}: expected off, closest or sticky")
        if not 0.0 < self.collider_keep <= 1.0:
            raise ConfigError(f"physics: collider_keep {self.collider_keep}: expected in (0, 1]")
        for name in ("margin_m", "reach_m", "projection_reach_m"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"physics: {name} {getattr(self, name)}: expected > 0")
        for name in ("gap_m", "preroll_s", "settle_s", "gravity", "projection_m"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"physics: {name} {getattr(self, name)}: expected ≥ 0")
        return self


@dataclass(frozen=True)
class SimulatedSequence:
    """The result of :func:`simulate_sequence`.

    Attributes:
        frames: the motion frame indices that were asked for, ascending.
        garments: per garment a (len(frames), G, 3) float64 array of world vertices, or None for a
            garment without free vertices (posed procedurally by the caller, :func:`pose_outfit`).
        stats: ``seconds``, ``simulated_frames`` (pre-roll included), ``seconds_per_frame`` (wall) and
            ``cpu_seconds_per_frame`` (this process's CPU time: seconds per frame per core),
            ``nan_frames``, ``free_vertices``, ``collider_vertices`` (VBD's contact mesh),
            ``projection_vertices`` (the projection's body part), ``projected_particle_substeps`` and
            ``deepest_projected_mm`` (how often and how deep cloth was found inside the body),
            ``edge_stretch_p99``/``_max`` (free edges, length over rest length − 1, over the returned frames).
    """

    frames: np.ndarray
    garments: list[np.ndarray]
    stats: dict


def require_engine():
    """Import newton (and warp), or raise ConfigError saying how to install it."""
    try:
        import newton
        import warp
    except ImportError as e:
        raise ConfigError(f"--physics needs the cloth engine newton ({e}); install it with "
                          "`pip install fite[physics]` (or `pip install newton`)") from None
    return newton, warp


def engine_versions() -> dict[str, str]:
    """``{"engine": "newton", "newton": …, "warp": …}`` for the subject's record."""
    newton, warp = require_engine()
    return {"engine": "newton", "newton": str(newton.__version__), "warp": str(warp.__version__)}


def free_vertices(outfit: Outfit, settings: PhysicsSettings) -> list[np.ndarray]:
    """Per garment a (G,) bool mask of the simulated vertices (``hang`` above ``pin_hang``)."""
    return [np.asarray(g.hang) > settings.pin_hang for g in outfit.garments]


def collider_vertices(body_rest: np.ndarray, free_points: np.ndarray, reach_m: float) -> np.ndarray:
    """Sorted ids of the body vertices within ``reach_m`` of a free garment point at rest."""
    from scipy.spatial import cKDTree

    if len(free_points) == 0:
        return np.zeros(0, np.int64)
    d, _ = cKDTree(free_points).query(body_rest, distance_upper_bound=reach_m)
    return np.flatnonzero(np.isfinite(d)).astype(np.int64)


def push_outside(x: np.ndarray, body_v: np.ndarray, body_f: np.ndarray, clearance: float, *,
                 rounds: int = 3) -> np.ndarray:
    """Points inside the body (winding number > 1/2) or within ``clearance`` of it moved to the closest
    body point plus ``clearance`` outwards: LBS of a pinned waistband dips into a flexed hip."""
    import igl

    if len(x) == 0:
        return x
    sign = igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER
    out = x.copy()
    for _ in range(rounds):  # in a crease the first push can land inside the other side
        sd, _, c, _ = igl.signed_distance(out, body_v, body_f, sign)
        near = sd < clearance - 1e-9
        if not near.any():
            break
        d = c[near] - out[near]  # inside: towards the surface; outside: towards it too, so flip
        d *= np.where(sd[near] < 0, 1.0, -1.0)[:, None]
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        out[near] = c[near] + clearance * d
    return out


def _submesh(faces: np.ndarray, keep: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The faces whose three vertices are kept, reindexed, and the kept ids that those faces use."""
    mask = np.zeros(n, bool)
    mask[keep] = True
    f = faces[mask[faces].all(1)]
    used = np.unique(f)
    remap = np.full(n, -1, np.int64)
    remap[used] = np.arange(len(used))
    return remap[f], used


def edge_stretch(v: np.ndarray, rest: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(..., E) relative stretch ``|e| / |e_rest| − 1`` of edges (E, 2) for vertices (..., G, 3)."""
    cur = np.linalg.norm(v[..., edges[:, 0], :] - v[..., edges[:, 1], :], axis=-1)
    ref = np.linalg.norm(rest[edges[:, 0]] - rest[edges[:, 1]], axis=-1)
    return cur / np.maximum(ref, 1e-12) - 1.0


def _schedule(poses: np.ndarray, transl: np.ndarray, last: int, fps: float, settings: PhysicsSettings):
    """Poses and translations of every simulated frame: pre-roll (the first frame's root placement, the
    other joints blended in from the rest pose), settle, then motion frames 0..last, and the index of
    motion frame 0 in that list."""
    n_pre = int(round(settings.preroll_s * fps))
    n_hold = int(round(settings.settle_s * fps))
    s = (np.arange(n_pre) / max(n_pre, 1))[:, None, None]
    pre_p = s * poses[0][None]  # rotation vectors scaled: the slerp from the rest pose
    pre_p[:, 0] = poses[0, 0]  # the root's rotation and the translation at once: a rigid placement
    pre_t = np.repeat(transl[:1], n_pre, 0)
    hold_p = np.repeat(poses[:1], n_hold, 0)
    hold_t = np.repeat(transl[:1], n_hold, 0)
    P = np.concatenate([pre_p, hold_p, poses[: last + 1]])
    T = np.concatenate([pre_t, hold_t, transl[: last + 1]])
    return P, T, n_pre + n_hold


@dataclass(frozen=True)
class _Scene:
    """The newton model of one outfit on the body's collider part, and where each piece lives in it."""

    model: object
    free: list[np.ndarray]
    sim_ids: list[int]
    """Garments with free vertices, in model order."""
    offsets: list[int]
    """First particle of each simulated garment."""
    collider: np.ndarray
    """Body vertex ids of the projection's part of the body (full resolution, ``projection_reach_m``)."""
    collider_rest: np.ndarray
    """(C, 3) rest vertices and (C, J) weights of the collider part, float64, for its per-frame LBS."""
    collider_weights: np.ndarray
    collider_faces: np.ndarray
    """(Fc, 3) faces of the collider part, indices into its vertices."""
    collider_rim: np.ndarray
    """(Fc,) bool: faces touching the part's boundary, where the sign of a distance is unreliable."""
    contact_rest: np.ndarray
    """(K, 3) rest vertices and (K, J) weights of the contact mesh in the model (the body within
    ``reach_m``, decimated to ``collider_keep``), after the garments from ``contact_offset`` on."""
    contact_weights: np.ndarray
    contact_offset: int
    kinematic: np.ndarray
    """Particle ids driven by LBS: pinned garment vertices and the collider."""


def _add_mesh(builder, wp, v: np.ndarray, f: np.ndarray, radius: float, fabric: Fabric | None) -> None:
    """One triangle mesh as cloth particles; ``fabric`` None: a massive, inert kinematic collider."""
    k = fabric or Fabric(density=1.0, stretch=0.0, damping=0.0, bending=0.0, bending_damping=0.0)
    builder.add_cloth_mesh(pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), scale=1.0, vel=wp.vec3(0.0, 0.0, 0.0),
                           vertices=v.astype(np.float32), indices=f.reshape(-1).tolist(), density=k.density,
                           tri_ke=k.stretch, tri_ka=k.stretch, tri_kd=k.damping, edge_ke=k.bending,
                           edge_kd=k.bending_damping, particle_radius=radius)


def _build_scene(newton, wp, outfit: Outfit, body, settings: PhysicsSettings) -> _Scene:
    """Every garment with free vertices, then the body within ``reach_m`` of them; pinned and body
    particles flagged kinematic; coloured for VBD and finalised on the CPU."""
    fabric = FABRICS[settings.fabric]
    free = free_vertices(outfit, settings)
    sim_ids = [i for i, m in enumerate(free) if m.any()]
    body_rest = body.vertices.detach().cpu().numpy().astype(np.float64)
    body_faces = body.faces.detach().cpu().numpy().astype(np.int64)
    builder = newton.ModelBuilder(up_axis=newton.Axis.Y, gravity=(0.0, -settings.gravity, 0.0))
    offsets, kinematic = [], []
    for i in sim_ids:
        g = outfit.garments[i]
        offsets.append(builder.particle_count)
        _add_mesh(builder, wp, g.vertices, g.faces, settings.margin_m, fabric)
        kinematic.append(offsets[-1] + np.flatnonzero(~free[i]))
    free_points = (np.concatenate([outfit.garments[i].vertices[free[i]] for i in sim_ids]) if sim_ids
                   else np.zeros((0, 3)))
    body_weights = body.weights.detach().cpu().numpy().astype(np.float64)
    near_f, near_v = _submesh(body_faces, collider_vertices(body_rest, free_points, settings.reach_m),
                              len(body_rest))
    contact_v, contact_f, contact_w = decimate_collider(body_rest[near_v], near_f, body_weights[near_v],
                                                        settings.collider_keep)
    coll_f, coll_v = _submesh(body_faces, collider_vertices(body_rest, free_points, settings.projection_reach_m),
                              len(body_rest))
    weights = body_weights[coll_v]
    contact_offset = builder.particle_count
    if len(contact_f):
        _add_mesh(builder, wp, contact_v, contact_f, settings.margin_m, None)
        kinematic.append(contact_offset + np.arange(len(contact_v)))
    kin = np.concatenate(kinematic) if kinematic else np.zeros(0, np.int64)
    flags = np.asarray(builder.particle_flags, np.int64)
    flags[kin] |= int(newton.ParticleFlags.KINEMATIC)
    builder.particle_flags = flags.tolist()
    builder.color(include_bending=False)
    return _Scene(builder.finalize(device="cpu"), free, sim_ids, offsets, coll_v, body_rest[coll_v], weights, coll_f,
                  _rim_faces(coll_f, len(coll_v)), contact_v, contact_w, contact_offset, kin)


def _rim_faces(faces: np.ndarray, n: int) -> np.ndarray:
    """(F,) bool: faces with a vertex on the mesh's boundary (an edge used by one face)."""
    if len(faces) == 0:
        return np.zeros(0, bool)
    uniq, count = edge_counts(faces)
    on_rim = np.zeros(n, bool)
    on_rim[uniq[count == 1].ravel()] = True
    return on_rim[faces].any(1)


def decimate_collider(v: np.ndarray, f: np.ndarray, w: np.ndarray, keep: float) -> tuple[np.ndarray, ...]:
    """The collider part (rest vertices ``v``, faces ``f``, skinning weights ``w``) reduced to ``keep`` of
    its faces by quadric edge collapse; each new vertex's weights are those of the closest point of the
    full mesh (barycentric), so its LBS follows the surface it stands for. ``keep`` 1: unchanged."""
    import igl

    if keep >= 1.0 or len(f) < 8:
        return v, f, w
    u, g, _, _ = igl.qslim(v, f.astype(np.int32), max(int(round(keep * len(f))), 4))
    used = np.unique(g)
    remap = np.full(len(u), -1, np.int64)
    remap[used] = np.arange(len(used))
    u, g = np.ascontiguousarray(u[used]), remap[g]
    _, face, c = igl.point_mesh_squared_distance(u, v, f)
    tri = f[face]
    bary = igl.barycentric_coordinates(c, v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]])
    return u, g.astype(np.int64), np.einsum("kt,ktj->kj", bary, w[tri])


def project_outside(x: np.ndarray, v: np.ndarray, body_v: np.ndarray, body_vel: np.ndarray, body_f: np.ndarray,
                    rim: np.ndarray, clearance: float, *, previous: np.ndarray | None = None,
                    previous_face: np.ndarray | None = None, dt: float = 0.0
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Particles ``x`` (N, 3) with velocities ``v`` inside the body part (``body_v``, ``body_f``; its
    vertices move at ``body_vel``) or within ``clearance`` of it, moved to the closest point plus
    ``clearance`` along the outward direction, their velocity into the body relative to the closest
    face's removed (an inelastic contact). With ``previous`` positions and closest faces (the last
    call's), a particle found inside instead goes back to its previous position moved by ``dt`` times
    its previous face's velocity, and takes that velocity (``sticky``). Closest points on ``rim`` faces
    are skipped: the part is open there and the sign of the distance means nothing. Returns the new
    positions and velocities, the mask of the moved particles, the signed distances before the move and
    each particle's closest face."""
    import igl

    if len(x) == 0 or len(body_f) == 0:
        return x, v, np.zeros(len(x), bool), np.full(len(x), np.inf), np.zeros(len(x), np.int64)
    sd, face, c, n = igl.signed_distance(x, body_v, body_f, igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    face = np.asarray(face, np.int64)
    hit = (sd < clearance) & ~rim[face]
    if not hit.any():
        return x, v, hit, sd, face
    x, v = x.copy(), v.copy()
    face_vel = body_vel[body_f].mean(1)  # (F, 3)
    push = hit
    if previous is not None:
        back = hit & (sd < 0)
        x[back] = previous[back] + dt * face_vel[previous_face[back]]
        v[back] = face_vel[previous_face[back]]
        face[back] = previous_face[back]
        push = hit & ~back
    d = (x[push] - c[push]) * np.where(sd[push] < 0, -1.0, 1.0)[:, None]  # outwards, from the surface
    length = np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where(length > 1e-9, d / np.maximum(length, 1e-12), n[push])  # on the surface: its pseudonormal
    x[push] = c[push] + clearance * d
    rel = v[push] - face_vel[face[push]]
    into = np.minimum((rel * d).sum(1), 0.0)
    v[push] -= into[:, None] * d
    return x, v, hit, sd, face


def _lbs_targets(scene: _Scene, outfit: Outfit, body, pose, transl,
                 deform: DeformOptions) -> tuple[np.ndarray, np.ndarray]:
    """(particles, 3) LBS positions at one simulated frame (pinned vertices pushed outside the posed
    body, the contact mesh skinned; free vertices: LBS too, not read) and the (C, 3) posed collider
    part at full resolution."""
    ctx = frame_context(body, pose, transl, deform)
    out = np.zeros((scene.model.particle_count, 3))
    for k, i in enumerate(scene.sim_ids):
        g = outfit.garments[i]
        x = skin_points(g.vertices, g.weights, ctx.A)
        pinned = ~scene.free[i]
        x[pinned] = push_outside(x[pinned], ctx.body_v, ctx.body_f, deform.clearance_m)
        out[scene.offsets[k]: scene.offsets[k] + g.num_vertices] = x
    if len(scene.contact_rest):
        out[scene.contact_offset:] = skin_points(scene.contact_rest, scene.contact_weights, ctx.A)
    return out, ctx.body_v[scene.collider]


def _project_state(state, dynamic: np.ndarray, collider_v: np.ndarray, collider_vel: np.ndarray, scene: _Scene,
                   clearance: float, memory: dict | None, dt: float) -> tuple[int, float]:
    """:func:`project_outside` applied to the free particles of a newton state in place (``memory``: the
    ``sticky`` mode's previous positions and faces, updated here; None: ``closest``); returns how many
    moved and the deepest signed distance among them (inf: none)."""
    q_all, qd_all = state.particle_q.numpy(), state.particle_qd.numpy()
    kw = {}
    if memory is not None and "x" in memory:
        kw = {"previous": memory["x"], "previous_face": memory["face"], "dt": dt}
    q, qd, moved, sd, face = project_outside(q_all[dynamic].astype(np.float64), qd_all[dynamic].astype(np.float64),
                                             collider_v, collider_vel, scene.collider_faces, scene.collider_rim,
                                             clearance, **kw)
    if memory is not None:
        memory["x"], memory["face"] = q, face
    if not moved.any():
        return 0, np.inf
    ids = dynamic[moved]
    q_all[ids] = q[moved].astype(np.float32)
    qd_all[ids] = qd[moved].astype(np.float32)
    state.particle_q.assign(q_all)
    state.particle_qd.assign(qd_all)
    return int(moved.sum()), float(sd[moved].min())


def simulate_sequence(outfit: Outfit, body, poses, transl, frames, settings: PhysicsSettings = PhysicsSettings(),
                      *, fps: float = 30.0, deform: DeformOptions | None = None, progress=None) -> SimulatedSequence:
    """Simulate ``outfit`` on ``body`` through a motion and return the garments at ``frames``.

    Args:
        outfit: garments fitted on the body's rest pose.
        body: the scan body (SkinnedBody).
        poses: (N, J, 3) axis-angle poses; transl: (N, 3); both float64-convertible.
        frames: motion frame indices to return (any order; simulated up to the largest).
        settings: solver, fabric, contact and pre-roll settings.
        fps: the motion's frame rate (an output frame is 1/fps seconds of simulation).
        deform: the clearance of pinned vertices over the body (None: the defaults).
        progress: a callable ``(done, total)`` called after each simulated frame, or None.

    Returns:
        SimulatedSequence (None for the garments without free vertices).
    """
    newton, wp = require_engine()
    settings = settings.validate()
    deform = deform or DeformOptions()
    poses = np.asarray(poses, np.float64)
    transl = np.asarray(transl, np.float64)
    frames = np.unique(np.asarray(frames, np.int64))
    if len(frames) == 0 or frames[0] < 0 or frames[-1] >= len(poses):
        raise ConfigError(f"physics: frames {frames.tolist()[:5]}…: expected indices in [0, {len(poses)})")
    t0, c0 = time.perf_counter(), time.process_time()
    scene = _build_scene(newton, wp, outfit, body, settings)
    solver = newton.solvers.SolverVBD(scene.model, iterations=settings.iterations, particle_enable_self_contact=True,
                                      particle_self_contact_margin=settings.margin_m,
                                      particle_self_contact_gap=settings.gap_m)
    s0, s1, control = scene.model.state(), scene.model.state(), scene.model.control()
    n_particles = scene.model.particle_count
    sim_ids, offsets, free = scene.sim_ids, scene.offsets, scene.free
    P, T, start = _schedule(poses, transl, int(frames[-1]), fps, settings)
    dt = 1.0 / (fps * settings.substeps)
    wanted = {int(f) + start: j for j, f in enumerate(frames)}
    results = {i: np.zeros((len(frames), outfit.garments[i].num_vertices, 3)) for i in sim_ids}
    nan_frames = 0
    target = wp.zeros(n_particles, dtype=wp.vec3, device="cpu")
    control.particle_target_q = target
    zero = np.zeros(3)
    dynamic = np.setdiff1d(np.arange(n_particles), scene.kinematic)
    prev, prev_part = _lbs_targets(scene, outfit, body, P[0], zero, deform)
    q = prev.astype(np.float32)  # the rest garment, rigidly placed on the first frame's root
    s0.particle_q.assign(q)
    s1.particle_q.assign(q)
    project = settings.body_projection != "off" and len(scene.collider) > 0 and len(dynamic) > 0
    memory = {} if settings.body_projection == "sticky" else None
    projections, deepest = 0, np.inf
    velocity = np.zeros(3)  # of the simulation frame, which translates with the root (Galilean)
    for k in range(len(P)):
        if k > 0:
            frame_velocity = (T[k] - T[k - 1]) * fps
            if np.any(frame_velocity != velocity):  # the root accelerates: the cloth keeps its world velocity
                qd = s0.particle_qd.numpy()
                qd[dynamic] -= (frame_velocity - velocity).astype(np.float32)
                s0.particle_qd.assign(qd)
                velocity = frame_velocity
            nxt, nxt_part = _lbs_targets(scene, outfit, body, P[k], zero, deform)
            solver.rebuild_bvh(s0)
            part_vel = (nxt_part - prev_part) * fps
            for s in range(settings.substeps):
                a = (s + 1) / settings.substeps
                now = (1.0 - a) * prev + a * nxt
                target.assign(now.astype(np.float32))
                solver.step(s0, s1, control, None, dt)
                s0, s1 = s1, s0
                if project:
                    moved, depth = _project_state(s0, dynamic, (1.0 - a) * prev_part + a * nxt_part, part_vel,
                                                  scene, settings.projection_m, memory, dt)
                    projections += moved
                    deepest = min(deepest, depth)
            prev, prev_part = nxt, nxt_part
        if k in wanted:
            q = s0.particle_q.numpy().astype(np.float64) + T[k]
            if not np.isfinite(q).all():
                nan_frames += 1
            for j, i in enumerate(sim_ids):
                results[i][wanted[k]] = q[offsets[j]: offsets[j] + outfit.garments[i].num_vertices]
        if progress is not None:
            progress(k + 1, len(P))
    stretch = [edge_stretch(results[i], outfit.garments[i].vertices,
                            (e := mesh_edges(outfit.garments[i].faces))[free[i][e].all(1)]).ravel()
               for i in sim_ids]
    stretch = np.concatenate(stretch) if stretch else np.zeros(1)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    stats = {"seconds": seconds, "simulated_frames": len(P), "seconds_per_frame": seconds / max(len(P), 1),
             "cpu_seconds_per_frame": cpu / max(len(P), 1),
             "nan_frames": nan_frames, "free_vertices": int(sum(int(m.sum()) for m in free)),
             "collider_vertices": len(scene.contact_rest), "projection_vertices": len(scene.collider),
             "projected_particle_substeps": projections,
             "deepest_projected_mm": float(1e3 * deepest) if np.isfinite(deepest) else None,
             "edge_stretch_p99": float(np.nanpercentile(stretch, 99)), "edge_stretch_max": float(np.nanmax(stretch))}
    return SimulatedSequence(frames, [results.get(i) for i in range(len(outfit.garments))], stats)


def settings_record(settings: PhysicsSettings) -> dict:
    """The subject's record of the engine and its settings (``subject.json``)."""
    return {**engine_versions(), **dataclasses.asdict(settings), "fabric_constants":
            dataclasses.asdict(FABRICS[settings.fabric])}
