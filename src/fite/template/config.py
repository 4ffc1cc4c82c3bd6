"""Settings of stage 1, the implicit canonical template (method §3), and its presets.

``TemplateConfig`` holds every setting of the network (§3.4), the correspondence search (§3.5), the
hand handling (§3.6), training (§3.3, §3.7) and extraction (§3.8). Its defaults are the published
values; ``PRESETS`` maps a preset name to a complete config (``fite.config.FiteConfig`` gathers it as
``template``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from fite.errors import ConfigError

INIT_JOINTS = (
    "pelvis",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
)
"""Joints whose inverse rigid transforms start Broyden (method §3.5 ``init_bones``), by SMPL name.
``left_shoulder`` is SMPL's shoulder (the upper-arm bone), never a collar/clavicle."""


@dataclass(frozen=True)
class TemplateConfig:
    """Stage 1 settings; defaults are the published ones (method §3)."""

    # ---------------------------------------------------------------- network (§3.4)
    width: int = 256
    """Hidden width of the occupancy MLP."""
    depth: int = 8
    """Hidden layers (the MLP has depth + 1 linear layers)."""
    skip_layer: int = 4
    """Layer that receives concat(h, cond embedding, xyz) / √2."""
    cond_embed_dim: int = 8
    """Pose-embedding width (Linear from the 3(J−1) non-root joint angles / π)."""
    softplus_beta: float = 100.0
    """Softplus β of the hidden activations."""
    init_radius: float = 1.0
    """Geometric init: the initial occupied sphere's radius scale (last-layer bias), metres."""
    encoding: str = "none"
    """Input of the first layer: ``none`` (xyz, published), ``grid`` (xyz and the features of a
    multi-resolution dense grid over the canonical cube, :mod:`fite.template.grid`) or ``fourier`` (xyz
    and its sines and cosines over ``fourier_octaves`` octaves). The options fit a body in fewer CPU
    steps but fill the region under loose garments with blobs (docs/templates.md); no preset uses them."""
    fourier_octaves: int = 6
    """Octaves of the sine/cosine encoding (``encoding="fourier"``): L frequencies 2^k π / side."""
    fourier_anneal: float = 0.0
    """Share of the training steps over which the octaves fade in, coarse to fine (0: all from the
    start): the fine octaves then fit detail after the coarse shape has settled."""
    grid_levels: int = 4
    """Grid levels (``encoding="grid"``)."""
    grid_features: int = 2
    """Features per grid point and level."""
    grid_base_resolution: int = 16
    """Grid points per axis of the coarsest level."""
    grid_max_resolution: int = 128
    """Grid points per axis of the finest level (128 over a ~2 m cube: ~16 mm spacing)."""
    grid_lr: float = 1e-2
    """Adam learning rate of the grid features (the MLP keeps ``lr``): each feature sees few points."""
    init: str = "sphere"
    """Start of the network: ``sphere`` (geometric initialisation, published) or ``body`` (then fitted
    to the canonical minimal body's occupancy for ``init_steps`` steps, :mod:`fite.template.body_init`;
    an option, so that a short run only has to learn where the clothing leaves the body)."""
    init_steps: int = 300
    """Steps of the body fit (``init="body"``)."""
    init_points: int = 4096
    """Labelled body points per step of the body fit."""
    init_pool: int = 90_000
    """Labelled body points drawn once for the body fit (8 of 9 near the surface)."""
    body_prior: float = 0.0
    """Logits per metre of the canonical minimal body's signed distance (positive inside, clamped to
    ±``body_prior_band``) added to the network's logit; the network then starts at zero output, so the
    initial template is the body (:mod:`fite.template.body_prior`). 0: off (the published field)."""
    body_prior_band: float = 0.03
    """Clamp of the prior's distance, metres: the prior pulls at most ``body_prior · band`` logits."""
    body_prior_resolution: int = 128
    """Cells per axis of the prior's distance grid over the skinning field's cube."""
    logit_scale: float = 1.0
    """Fixed factor on the output logit (1 = published). Geometric init gives a logit of about one
    per metre, so telling the ±5 mm near-hand points apart (logit ≈ ±5) needs a ~1000× sharper
    field; Adam reaches that only after thousands of steps. An option (no preset sets it): a factor
    here starts the field that sharp, the same zero level set, and scales Adam's steps in logit space."""

    # ---------------------------------------------------------------- correspondences (§3.5)
    init_joints: tuple[str, ...] = INIT_JOINTS
    """Joints (by name) whose inverse bone transforms give the Broyden starts."""
    max_iterations: int = 50
    """Broyden iterations."""
    convergence: float = 1e-5
    """A start converged when its residual |x_d(x_c) − x_d| < this, metres."""
    divergence: float = 1.0
    """A start stops (diverged) when its residual exceeds this, metres."""
    dedup_distance: float = 1e-3
    """Valid candidates of one point closer than this are one candidate (pool), metres."""
    correspondences: str = "per-step"
    """``per-step``: fresh points and a Broyden solve of every start on every batch (published);
    ``pool``: solve once per frame's point pool and draw from it (fite's speed-up: the field is fixed, so
    the candidates never change; the CPU presets use it)."""
    pool_points: int = 20_000
    """Sample points per frame in the pool (near-surface and uniform in the published 8:1 ratio)."""
    pool_refresh: int = 0
    """Rebuild the pool with fresh samples every this many steps (0: never)."""
    prune: bool = True
    """Pool keeps only the valid, de-duplicated candidates (else all starts with a mask)."""
    chunk_size: int = 200_000
    """Broyden problems solved together (memory bound)."""
    broyden_backend: str = "auto"
    """``numba`` (compiled CPU kernel), ``torch`` (batched tensor code on any device, as published)
    or ``auto`` (numba on CPU)."""

    # ---------------------------------------------------------------- training data (§3.3)
    batch_size: int = 8
    """Frames per step."""
    points_per_frame: int = 5000
    """Near-surface points per frame per step."""
    global_points_per_frame: int = 625
    """Uniform box points per frame per step (published 5000 // 8)."""
    local_sigma: float = 0.025
    """Std of the Gaussian offsets of near-surface points, metres."""
    global_box: str = "fixed"
    """Box of the uniform points: ``fixed`` (published: [−``global_half_extent``, +``global_half_extent``]³
    about the origin of the translation-free scan) or ``scaled`` (the posed scan's bbox centre ±
    ``global_scale`` × its largest half extent: any body size or placement)."""
    global_half_extent: float = 1.8
    """Half side of the ``fixed`` box, metres (published 1.8)."""
    global_scale: float = 2.0
    """Scale of the ``scaled`` box (2 ≈ the published ±1.8 m for SMPL)."""
    occupancy_accuracy: float = 1.0
    """Winding-number accuracy for the labels (libigl Barnes–Hut)."""

    # ---------------------------------------------------------------- hands (§3.6)
    hand_handling: bool = True
    """Invalidate candidates in the finger boxes and supervise the hands from the minimal body."""
    palm_fraction: float = 0.5
    """Palm centre = wrist + this × (hand joint − wrist), canonical pose."""
    hand_box: tuple[float, float, float] = (0.2, 0.08, 0.1)
    """Finger box: x from the palm centre outwards by [0], |y − y_palm| < [1], |z − z_palm| < [2]."""
    hand_margin: float = 0.03
    """Near-hand vertices: x beyond the palm centre minus this, metres."""
    hand_sigma: float = 0.005
    """Std of the near-hand offsets along the vertex normal, metres."""
    hand_points: int = 1440
    """Near-hand points per step (the published count of selected vertices)."""
    hand_box_fraction: float = 0.0
    """Share of the near-hand points drawn uniformly in the finger boxes instead of near the hand's
    surface, labelled by the minimal body too (published: 0). In the boxes every scan candidate is
    invalid, so a short run otherwise leaves thin spurious sheets beyond the fingertips."""
    hand_pool: int = 40_000
    """Labelled near-hand points drawn once, from which each step takes ``hand_points``."""

    # ---------------------------------------------------------------- optimisation (§3.7)
    steps: int = 8000
    """Optimiser steps (exact; the published loop rounds up to an epoch)."""
    lr: float = 1e-3
    """Adam learning rate."""
    lr_decay: str = "none"
    """Learning-rate schedule: ``none`` (published: constant) or ``cosine`` (from ``lr`` down to
    ``lr_final × lr`` at the last step; a function of the step, so a resumed run continues it)."""
    lr_final: float = 0.05
    """Final learning rate of the cosine schedule, as a fraction of ``lr``."""
    train_precision: str = "float32"
    """Matrix products of the hidden layers while training: ``float32`` (published), ``bfloat16``
    (autocast; the input, skip and output layers stay float32, so coordinates keep full precision)
    or ``auto`` (bfloat16 where the CPU has AMX / AVX512-BF16 or on a CUDA device with bf16, float32
    elsewhere). Extraction always runs in float32."""
    grad_clip: float = 0.1
    """Gradient-norm clip before every step."""
    soft_blend: float = 5.0
    """Softmax aggregation sharpness over candidates."""
    log_every: int = 50
    """Steps between log.jsonl lines."""
    checkpoint_every: int = 1000
    """Steps between checkpoints."""

    # ---------------------------------------------------------------- extraction (§3.8)
    resolution: int = 512
    """Marching-cubes cells per axis of the finest level of the mesh the template points are sampled
    from (published 512; 256 or less in the CPU presets)."""
    mesh_resolution: int | None = 256
    """Cells per axis of the template mesh (``verts_mesh``: the posmaps' rasterised mesh), extracted
    separately when it differs from ``resolution`` (published: 256 for the mesh, 512 for the points);
    None: the one mesh at ``resolution`` serves both."""
    coarse_resolution: int = 32
    """Cells per axis of the first, dense level; refinement doubles it up to ``resolution``."""
    num_points: int = 50_000
    """Points sampled on the template (farthest-point on the mesh vertices)."""
    eval_chunk: int = 65_536
    """Points per network call during extraction."""
    fill_finger_gaps: bool = False
    """Before marching cubes, fill every slice across the hands (from ``hand_margin`` inside the wrist
    joint to the far end of the §3.6 finger box) to the convex hull of its inside part
    (``extract.fill_slices_convex``): finger gaps below the grid's cell otherwise leave handles, and
    the template is then not genus 0 (published: not done)."""

    def validate(self) -> TemplateConfig:
        """Raise ConfigError for inconsistent settings; return self."""
        if self.correspondences not in ("pool", "per-step"):
            raise ConfigError(
                f"template.correspondences {self.correspondences!r}: expected 'pool' or 'per-step'"
            )
        if self.global_box not in ("fixed", "scaled") or not self.global_half_extent > 0 \
                or not self.global_scale > 0:
            raise ConfigError(f"template.global_box {self.global_box!r} / global_half_extent "
                              f"{self.global_half_extent} / global_scale {self.global_scale}: expected 'fixed' "
                              "or 'scaled' and positive sizes")
        m, c = self.mesh_resolution, self.coarse_resolution
        if m is not None and (m < c or m % c or (m // c) & (m // c - 1)):
            raise ConfigError(f"template.mesh_resolution {m} / coarse_resolution {c}: expected None or a "
                              "power-of-two multiple of coarse_resolution")
        if not 0 < self.skip_layer < self.depth:
            raise ConfigError(f"template.skip_layer {self.skip_layer}: expected 1..{self.depth - 1}")
        r, c = self.resolution, self.coarse_resolution
        if c < 2 or r < c or r % c or (r // c) & (r // c - 1):
            raise ConfigError(
                f"template.resolution {r} / coarse_resolution {c}: expected a power-of-two ratio"
            )
        if self.lr_decay not in ("none", "cosine") or not 0 < self.lr_final <= 1:
            raise ConfigError(f"template.lr_decay {self.lr_decay!r} / lr_final {self.lr_final}: expected "
                              "'none' or 'cosine' and a final fraction in (0, 1]")
        if not self.lr > 0 or not self.grad_clip > 0:
            raise ConfigError(f"template.lr {self.lr} / grad_clip {self.grad_clip}: expected > 0")
        if not 0 <= self.hand_box_fraction <= 1:
            raise ConfigError(f"template.hand_box_fraction {self.hand_box_fraction}: expected a "
                              "fraction in [0, 1]")
        if self.encoding not in ("none", "grid", "fourier") or not 1 <= self.fourier_octaves <= 16 \
                or not 0 <= self.fourier_anneal <= 1:
            raise ConfigError(f"template.encoding {self.encoding!r} / fourier_octaves {self.fourier_octaves}: "
                              "expected 'none', 'grid' or 'fourier', 1..16 octaves and an anneal share in [0, 1]")
        if self.encoding == "grid" and not (
                1 <= self.grid_levels <= 16 and 1 <= self.grid_features <= 64
                and 2 <= self.grid_base_resolution <= self.grid_max_resolution <= 512 and self.grid_lr > 0):
            raise ConfigError(f"template grid: levels {self.grid_levels}, features {self.grid_features}, "
                              f"resolutions {self.grid_base_resolution}..{self.grid_max_resolution}, lr "
                              f"{self.grid_lr}; expected 1..16, 1..64, 2 ≤ base ≤ max ≤ 512 and lr > 0")
        if self.body_prior < 0 or self.body_prior_band <= 0 or self.body_prior_resolution % 4 \
                or self.body_prior_resolution < 8:
            raise ConfigError(f"template.body_prior {self.body_prior} / body_prior_band {self.body_prior_band} / "
                              f"body_prior_resolution {self.body_prior_resolution}: expected a prior ≥ 0, a "
                              "band > 0 and a resolution that is a multiple of 4, at least 8")
        if self.body_prior > 0 and self.init == "body":
            raise ConfigError("template.body_prior with init='body': the prior already starts the field at "
                              "the body; expected init='sphere'")
        if self.init not in ("sphere", "body") or self.init_steps < 0 or self.init_points < 1 \
                or self.init_pool < 9:
            raise ConfigError(f"template.init {self.init!r} / init_steps {self.init_steps} / init_points "
                              f"{self.init_points} / init_pool {self.init_pool}: expected 'sphere' or "
                              "'body', steps ≥ 0, points ≥ 1 and a pool ≥ 9")
        if self.broyden_backend not in ("auto", "numba", "torch"):
            raise ConfigError(f"template.broyden_backend {self.broyden_backend!r}: expected 'auto', "
                              "'numba' or 'torch'")
        if self.train_precision not in ("float32", "bfloat16", "auto"):
            raise ConfigError(f"template.train_precision {self.train_precision!r}: expected 'float32', "
                              "'bfloat16' or 'auto'")
        for name in ("steps", "batch_size", "points_per_frame", "pool_points", "width"):
            if getattr(self, name) < 1:
                raise ConfigError(f"template.{name} {getattr(self, name)}: expected >= 1")
        return self


def paper() -> TemplateConfig:
    """The published settings (method §3.1): batch 8, 5000 + 625 points in the fixed ±1.8 m box, fresh
    points and a Broyden solve every step, 8000 steps, the 256 mesh and 50 000 points from the 512 mesh."""
    return TemplateConfig()


def _small_network() -> TemplateConfig:
    """A 6×128 network (skip at 3), batch 2 × (1000 + 125) points, 200 near-hand points per frame,
    3000 steps at the published constant learning rate, 256³ extraction: the base of ``demo``
    (about 30 ms a step on one idle core)."""
    return TemplateConfig(
        width=128,
        depth=6,
        skip_layer=3,
        batch_size=2,
        points_per_frame=1000,
        global_points_per_frame=125,
        global_box="scaled",
        global_scale=1.2,
        correspondences="pool",
        pool_points=20_000,
        hand_points=200,
        steps=3000,
        lr=1e-3,
        resolution=256,
        mesh_resolution=None,
        coarse_resolution=64,
        num_points=50_000,
        checkpoint_every=500,
    )


def cpu_small() -> TemplateConfig:
    """≤ 10 min per outfit on 2 CPU cores: the published 8×256 network, small batches, 8000 steps at
    twice the published rate with a cosine decay, bfloat16 where the CPU has it, 256³ extraction with
    the finger gaps filled (the measurements behind each value: docs/presets.md)."""
    return dataclasses.replace(_small_network(), width=256, depth=8, skip_layer=4, batch_size=3,
                               steps=8000, lr=2e-3, lr_decay="cosine", checkpoint_every=500,
                               train_precision="auto", fill_finger_gaps=True, hand_box_fraction=0.25)


def demo() -> TemplateConfig:
    """``fite demo``: the 6×128 network of :func:`_small_network`, 1800 steps (~35 ms each on 2 cores),
    128³ extraction, the body prior (400 logits per metre, ±3 cm) with the network's logit ×300; about a
    minute per outfit (docs/templates.md)."""
    return dataclasses.replace(_small_network(), steps=1800, resolution=128, coarse_resolution=32,
                               num_points=10_000, checkpoint_every=600, body_prior=400.0, logit_scale=300.0)


def tiny() -> TemplateConfig:
    """The CI smoke run (``fite demo --preset tiny``): a 4×64 network, 1500 steps (~8 ms each), 64³ extraction."""
    return TemplateConfig(
        width=64, depth=4, skip_layer=2, batch_size=2, points_per_frame=500, global_points_per_frame=60,
        global_box="scaled", global_scale=1.2, correspondences="pool", pool_points=4000, hand_points=100,
        hand_pool=5000, steps=1500, checkpoint_every=500, log_every=50, resolution=64, mesh_resolution=None,
        coarse_resolution=16, num_points=2000,
    )


PRESETS = {"tiny": tiny, "demo": demo, "cpu-small": cpu_small, "paper": paper}
"""The shared preset vocabulary (``fite._util.stage_args.PRESET_NAMES``)."""


def preset(name: str, **overrides) -> TemplateConfig:
    """The named preset with ``overrides`` replaced; ConfigError for an unknown name or key."""
    if name not in PRESETS:
        raise ConfigError(f"preset {name!r}: expected one of {', '.join(PRESETS)}")
    cfg = PRESETS[name]()
    known = {f.name for f in dataclasses.fields(cfg)}
    bad = [k for k in overrides if k not in known]
    if bad:
        raise ConfigError(f"template config has no setting {bad[0]!r}")
    return dataclasses.replace(cfg, **overrides).validate()
