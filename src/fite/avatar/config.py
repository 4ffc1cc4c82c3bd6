"""Settings of stage 2, the point avatar (method §4.4–§4.6, §7.2), its presets and YAML round trip.

``AvatarConfig`` holds every setting of the networks (§4.4), the forward pass (§4.5), the losses and
their schedules (§4.6), optimisation, checkpointing and novel-scan fitting (§7.2). Its defaults are the
published values; ``PRESETS`` maps a preset name to a complete config. YAML is plain data: dumped
from ``dataclasses.asdict`` and read back with ``yaml.safe_load`` + :func:`from_dict`.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

from fite._util.settings import parse_sets, read_yaml_mapping, replace_from
from fite.errors import ConfigError

WIRINGS = ("corrected", "published")
UP_MODES = ("upconv", "upsample")
FIT_INITS = ("nearest", "zeros", "mean")
METHODS = ("fite", "pop")
"""``method``: FITE's template point avatar, or the POP baseline on UV posmaps of the body (§7.2)."""
NOVELTY_FALLBACKS = ("nearest", "mean", "range", "base")
NORMAL_SOURCES = ("decoder", "template", "blend")
INFERENCE_KEYS = ("novelty_gate", "novelty_low", "novelty_high", "novelty_fallback", "novelty_frames",
                  "output_normals")
"""Settings a trained run may change at inference (``fite evaluate|animate|fit --set``)."""
FIT_KEYS = ("fit_iterations", "fit_lr", "fit_init")
"""Settings ``fite fit`` may change besides the inference ones."""


PRECISIONS = ("float32", "bfloat16", "auto")
"""Training precisions (``AvatarConfig.train_precision``)."""
FRAMINGS = ("fit", "published")
"""Posmap placements (``AvatarConfig.posmap_framing``)."""


@dataclass(frozen=True)
class AvatarConfig:
    """Stage 2 settings; defaults are the published ones (method §4, ``configs/step3.yaml``)."""

    method: str = "fite"
    """``fite`` (template points, 4-view posmaps) or ``pop`` (the POP baseline: the body's UV posmaps)."""
    # ---------------------------------------------------------------- data (§4.2, §4.3)
    posmap_size: int = 256
    """Posmap height and width, pixels (published 256)."""
    num_points: int = 50_000
    """Template points per subject (``verts_downsampled``; published 50000)."""
    scan_points: int = 0
    """Scan points per frame used by the losses, a fixed subset drawn once (0: all points)."""
    uv_size: int = 128
    """POP: input UV posmap and geometric feature map size, pixels (published 128)."""
    uv_query_size: int = 256
    """POP: query UV grid size; its valid pixels are the points (published 256)."""
    uv_template: str = ""
    """POP: a UV template OBJ on the body's faces (e.g. SMPL's); "" = Anny's own layout, else xatlas's."""
    leg_angle_deg: float = 15.0
    """Canonical (Da-pose) hip spread, degrees (method §1.2); templates must match."""
    posmap_framing: str = "fit"
    """Placement of the template in the 4 posmap views: ``fit`` (its bbox centre in the middle, scaled
    down only if it would leave the views; any body) or ``published`` (the published SMPL placement
    y_ndc = y' + 0.25, scale 1; it puts 10–26% of Anny's canonical body outside the views, so no preset
    uses it: docs/paper-mapping.md deviation 20)."""
    # ---------------------------------------------------------------- networks (§4.4)
    nf: int = 16
    """U-Net base width."""
    c_pose: int = 64
    """Pose-feature channels, all views together (each U-Net outputs c_pose / views)."""
    c_geom: int = 64
    """Geometric-feature channels per point."""
    hidden: int = 256
    """Decoder width."""
    corrector_hidden: int = 64
    """Corrector width."""
    up_mode: str = "upconv"
    """Up-op of the inner U-Net up blocks: ``upconv`` (transposed conv) or ``upsample``."""
    unet_wiring: str = "corrected"
    """``corrected`` (POP's fix, default) or ``published`` (upconv3 reused, C5 input 12·nf)."""
    use_dropout: bool = False
    """Dropout 0.5 in the U-Net up blocks (published false)."""
    # ---------------------------------------------------------------- forward (§4.5)
    residual_scaling: float = 0.01
    """Scale of the rotated decoder residual, metres per unit."""
    predeform: bool = True
    """Use the template corrector C."""
    predeform_scaling: float = 0.005
    """Scale of the corrector offset, metres per unit."""
    feature_init_std: float = 0.01
    """Std of the N(0, σ²) initial geometric features."""
    novelty_gate: bool = False
    """At inference, blend residuals and normals towards what training saw where the pose features
    are new (:mod:`fite.avatar.novelty`; not in the paper)."""
    novelty_low: float = 2.0
    """Pose novelty (distance to the nearest training feature / their spacing) where the gate starts to close."""
    novelty_high: float = 4.0
    """Pose novelty where the gate is closed (only the fallback remains)."""
    novelty_fallback: str = "mean"
    """What a closed gate keeps: the training frames' ``mean`` outputs at that point, the ``nearest``
    frame's, the outputs clamped to the ``range`` the training frames spanned there, or no residual
    (``base``: the point stays on the corrected template; the normal as ``mean``)."""
    novelty_frames: int = 64
    """Training poses per subject kept in the reference (farthest-point sampled)."""
    output_normals: str = "decoder"
    """Normals of the predicted points at inference: the decoder's normal head (``decoder``, published),
    the template's normals posed by each point's LBS rotation (``template``; not in the paper: a
    short run's normal head extrapolates worse than the template, docs/unseen-motions.md), or the
    normalised mean of the two unit normals (``blend``). Training always fits the normal head."""
    # ---------------------------------------------------------------- losses (§4.6)
    w_s2m: float = 1e4
    """Weight of the scan-to-model Chamfer term."""
    w_m2s: float = 1e4
    """Weight of the point-to-plane model-to-scan term."""
    w_normal: float = 1.0
    """Weight of the normal L1 term once it is on."""
    w_rgl: float = 2000.0
    """Residual regulariser weight (corrector regulariser gets w_rgl / 5)."""
    w_latent: float = 1.0
    """Geometric-feature regulariser weight."""
    normal_start_epoch: int = 250
    """Epoch from which the normal loss has its full weight (1e-6 × before; published 250)."""
    decay_start: int = 250
    """First epoch of the w_rgl decay (× 0.85 every ``decay_every``)."""
    decay_every: int = 400
    """Epochs per w_rgl decay step."""
    rise_every: int = 400
    """Epochs per w_normal rise step (× 1.05) after ``normal_start_epoch``."""
    # ---------------------------------------------------------------- optimisation
    lr: float = 3e-4
    """Adam learning rate of the networks."""
    lr_geomfeat: float = 5e-4
    """Adam learning rate of the geometric features."""
    epochs: int = 401
    """Training epochs (an epoch is every training frame of every subject once)."""
    batch_size: int = 4
    """Frames per step (mixed subjects; drop_last)."""
    checkpoint_every: int = 1000
    """Steps between checkpoints (the last step is always saved)."""
    log_every: int = 10
    """Steps between log.jsonl lines."""
    preview_every: int = 500
    """Steps between PNG previews of predictions (0: never)."""
    train_precision: str = "float32"
    """Network forward while training: ``float32`` (published), ``bfloat16`` (autocast; the outputs and the
    losses stay float32) or ``auto`` (bfloat16 on a CUDA device with bf16 or a CPU with AMX / AVX512-BF16,
    float32 elsewhere). No preset turns it on: on CPUs without bf16 it is slower, and on a GPU it is
    unmeasured (``benchmarks/gpu_check.py`` times both)."""
    compile: bool = False
    """Train through ``torch.compile`` of the networks (the checkpoints keep the plain modules). No preset
    turns it on (docs/gpu.md: what it cost and gained on a CPU)."""
    # ---------------------------------------------------------------- novel scan (§7.2)
    fit_iterations: int = 401
    """Feature-only optimisation steps against one scan."""
    fit_lr: float = 5e-4
    """Adam lr of the fitted features (÷10 after half the iterations)."""
    fit_init: str = "nearest"
    """Initial features: ``nearest`` (canonical NN transfer), ``zeros`` or ``mean``."""

    def validate(self) -> AvatarConfig:
        """Raise ConfigError for inconsistent settings; returns self."""
        checks = [
            (self.posmap_size >= 32 and self.posmap_size & (self.posmap_size - 1) == 0,
             "posmap_size", "a power of two ≥ 32"),
            (self.num_points > 0, "num_points", "positive"),
            (self.scan_points >= 0, "scan_points", "≥ 0"),
            (self.c_pose % 4 == 0 and self.c_pose > 0, "c_pose", "a positive multiple of 4"),
            (self.unet_wiring in WIRINGS, "unet_wiring", f"one of {WIRINGS}"),
            (self.up_mode in UP_MODES, "up_mode", f"one of {UP_MODES}"),
            (self.fit_init in FIT_INITS, "fit_init", f"one of {FIT_INITS}"),
            (0 < self.novelty_low < self.novelty_high, "novelty_low/novelty_high", "0 < low < high"),
            (self.novelty_fallback in NOVELTY_FALLBACKS, "novelty_fallback", f"one of {NOVELTY_FALLBACKS}"),
            (self.novelty_frames >= 2, "novelty_frames", "≥ 2"),
            (self.output_normals in NORMAL_SOURCES, "output_normals", f"one of {NORMAL_SOURCES}"),
            (self.batch_size > 0 and self.epochs >= 0, "batch_size/epochs", "positive"),
            (self.checkpoint_every > 0 and self.log_every > 0, "checkpoint_every/log_every",
             "positive"),
            (min(self.nf, self.c_geom, self.hidden, self.corrector_hidden) > 0,
             "nf/c_geom/hidden/corrector_hidden", "positive widths"),
            (0.0 <= self.leg_angle_deg <= 45.0, "leg_angle_deg", "0 to 45 degrees"),
            (min(self.residual_scaling, self.predeform_scaling, self.feature_init_std) >= 0.0,
             "residual_scaling/predeform_scaling/feature_init_std", "≥ 0"),
            (min(self.w_s2m, self.w_m2s, self.w_normal, self.w_rgl, self.w_latent) >= 0.0,
             "w_s2m/w_m2s/w_normal/w_rgl/w_latent", "loss weights ≥ 0"),
            (min(self.lr, self.lr_geomfeat, self.fit_lr) > 0.0, "lr/lr_geomfeat/fit_lr", "positive"),
            (min(self.normal_start_epoch, self.decay_start, self.preview_every, self.fit_iterations) >= 0,
             "normal_start_epoch/decay_start/preview_every/fit_iterations", "≥ 0"),
            (min(self.decay_every, self.rise_every) > 0, "decay_every/rise_every", "positive"),
            (self.unet_wiring != "published" or self.posmap_size >= 128, "unet_wiring",
             "'corrected' for posmaps below 128² (the published reuse needs ≥ 6 levels)"),
            (self.method in METHODS, "method", f"one of {METHODS}"),
            (self.posmap_framing in FRAMINGS, "posmap_framing", f"one of {FRAMINGS}"),
            (self.train_precision in PRECISIONS, "train_precision", f"one of {PRECISIONS}"),
        ]
        if self.method == "pop":
            checks += [
                (self.uv_size >= 32 and self.uv_size & (self.uv_size - 1) == 0, "uv_size", "a power of two ≥ 32"),
                (self.uv_query_size >= self.uv_size, "uv_query_size", f"≥ uv_size ({self.uv_size})"),
                (self.unet_wiring != "published" or self.uv_size >= 128, "unet_wiring",
                 "'corrected' for UV posmaps below 128²"),
                (not self.predeform, "predeform", "false (POP has no template corrector)"),
                (not self.novelty_gate, "novelty_gate", "false (the gate is a fite option)"),
                (self.output_normals == "decoder", "output_normals", "'decoder' (POP has no template)"),
                (self.fit_init != "nearest", "fit_init", "'mean' (POP's) or 'zeros'"),
            ]
        for ok, name, expected in checks:
            if not ok:
                raise ConfigError(f"avatar config: field {name!r} is {getattr(self, name.split('/')[0])!r}; "
                                  f"expected {expected}")
        return self


def paper() -> AvatarConfig:
    """The published settings (method §4, ``configs/step3.yaml``)."""
    return AvatarConfig()


def cpu_small() -> AvatarConfig:
    """2-core CPU quality: 128² posmaps, 10k points, narrower networks.

    Loss weights keep their published values; the schedules are scaled to the shorter run (the
    normal loss turns on at ~60% of training, as 250/401 does in the paper).
    """
    return AvatarConfig(
        posmap_size=128, num_points=10_000, scan_points=10_000, uv_size=64, uv_query_size=128, nf=8,
        c_pose=32, c_geom=32, hidden=128, corrector_hidden=32, epochs=60, normal_start_epoch=36, decay_start=36,
        decay_every=400, rise_every=400, checkpoint_every=500, log_every=10, preview_every=500,
        fit_iterations=300,
    )


def demo() -> AvatarConfig:
    """``fite demo``: 64² posmaps, 10k points, cpu-small widths, a few minutes for 3 subjects; the
    novelty gate is on and the output normals blend the normal head's with the template's (what each
    does on unseen motions: docs/unseen-motions.md)."""
    return dataclasses.replace(cpu_small(), posmap_size=64, scan_points=5000, epochs=40,
                               normal_start_epoch=24, decay_start=24, checkpoint_every=100,
                               preview_every=0, novelty_gate=True, output_normals="blend")


def tiny() -> AvatarConfig:
    """The CI smoke run (``fite demo --preset tiny``): 32² posmaps, 2000 points, narrow networks."""
    return AvatarConfig(
        posmap_size=32, num_points=2000, scan_points=2000, uv_size=32, uv_query_size=64, nf=4, c_pose=16, c_geom=16, hidden=64,
        corrector_hidden=16, epochs=100, batch_size=4, normal_start_epoch=60, decay_start=60,
        checkpoint_every=100, log_every=5, preview_every=0, fit_iterations=20,
    )


PRESETS = {"tiny": tiny, "demo": demo, "cpu-small": cpu_small, "paper": paper}
"""The shared preset vocabulary (``fite._util.stage_args.PRESET_NAMES``)."""


def with_method(cfg: AvatarConfig, method: str) -> AvatarConfig:
    """``cfg`` for ``method``: POP's published constants where they differ from FITE's (method §7.2).

    POP rotates its residual by the body's local frames scaled by 0.02 (FITE: 0.01), has no corrector,
    and fits a new outfit from the mean of the trained feature maps. Its one U-Net gets twice FITE's
    per-view width (published 32 against 16), keeping the preset's ratio. Everything else (losses,
    weights, schedules, optimiser, batch, epochs, decoder) is shared.
    """
    if method not in METHODS:
        raise ConfigError(f"--method {method!r}: expected one of {', '.join(METHODS)}")
    if method == cfg.method:  # already that method's settings (e.g. a POP run's own config.yaml)
        return cfg
    if method == "fite":
        raise ConfigError("avatar settings of method pop cannot be turned back into fite's; start from a "
                          "fite preset or config")
    return dataclasses.replace(cfg, method="pop", residual_scaling=0.02, predeform=False, novelty_gate=False,
                               output_normals="decoder", fit_init="mean", nf=2 * cfg.nf)


def method_adjust(method: str | None):
    """The ``adjust`` step of settings resolution for ``--method``: the preset and any ``--config`` file
    hold FITE's settings (or a POP run's own), then :func:`with_method` turns them into ``method``'s;
    without ``--method`` the file's ``method`` (default fite) stays."""
    return lambda cfg: with_method(cfg, method or cfg.method)


def preset(name: str) -> AvatarConfig:
    """The named preset's complete config."""
    if name not in PRESETS:
        raise ConfigError(f"preset {name!r}: expected one of {', '.join(PRESETS)}")
    return PRESETS[name]()


def from_dict(d: dict, *, base: AvatarConfig | None = None, where: str = "config") -> AvatarConfig:
    """Rebuild a config from plain data over ``base`` (default: the published one), validated."""
    return replace_from(AvatarConfig() if base is None else base, d, where=where).validate()


def apply_sets(cfg: AvatarConfig, sets: list[str] | None) -> AvatarConfig:
    """Apply ``--set key=value`` overrides (the key may carry an ``avatar.`` prefix)."""
    d = parse_sets(sets)
    d = {**{k: v for k, v in d.items() if k != "avatar"}, **d.get("avatar", {})}
    return from_dict(d, base=cfg, where="--set")


def save_config(path: str | os.PathLike, cfg: AvatarConfig, extra: dict) -> None:
    """Write ``config.yaml``: the resolved avatar config plus run facts (preset, subjects, version)."""
    import yaml

    from fite._util.io import atomic_write

    blob = dict(extra)
    blob["avatar"] = dataclasses.asdict(cfg)
    with atomic_write(path, "w") as f:
        yaml.safe_dump(blob, f, sort_keys=False)


def load_config(path: str | os.PathLike) -> tuple[AvatarConfig, dict]:
    """Read ``config.yaml`` written by :func:`save_config` → (config, the other entries)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: file not found; is this a fite run folder?")
    blob = read_yaml_mapping(path, "run settings")
    if "avatar" not in blob:
        raise ConfigError(f"{path}: missing key 'avatar'; not a fite avatar run config")
    cfg = from_dict(blob.pop("avatar"), where=str(path))
    return cfg, blob
