"""One configuration for a whole fite run (``FiteConfig``) and its presets with time budgets.

Each stage keeps its own typed settings (``SkinningConfig``, ``TemplateConfig``, ``AvatarConfig``);
``FiteConfig`` gathers them with the data-generation and evaluation settings that ``fite demo`` needs,
so one preset name fixes everything. Presets:

- ``tiny``: the CI smoke test (≤ 3 min on 2 cores, Anny's cold build included);
- ``demo``: the README's main job (≤ 15 min on 2 cores, excluding ``pip install``);
- ``cpu-small``: the settings the stage issues' goals are measured at (hours for the whole demo);
- ``paper``: the published settings (a GPU; days on a CPU).

The stage presets are named too (``template_preset``, ``avatar_preset``) because the stages run as
their own ``fite`` commands, which take a preset name; the resolved stage configs are recorded in the
run's ``demo.yaml``. ``budget_minutes`` is the per-stage time budget the demo is measured against.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from fite.avatar import config as avatar_config
from fite.errors import ConfigError
from fite.skinning.solver import SkinningConfig
from fite.template import config as template_config

__all__ = ["SynthSettings", "EvaluationSettings", "FiteConfig", "PRESETS", "preset", "to_dict"]

STAGES = ("body", "synth", "skinning", "template", "train", "animate", "evaluate", "report")
"""The demo's stages, in order."""


@dataclass(frozen=True)
class SynthSettings:
    """The demo's synthetic subjects: one per outfit, all on the same body and motion."""

    outfits: tuple[str, ...] = ("tights", "skirt", "long-dress")
    motion: str = "walk"
    """Procedural motion of the training and interpolation-test frames. On a real CMU motion never
    trained on, 10 walking frames per outfit gave the loose garments' avatar 0.7× its base error and
    12 frames of ``range-of-motion`` 1.2–1.4× (docs/unseen-motions.md): at the demo's frame count the
    range of motion is too sparse, so the presets keep the walk."""
    seconds: float = 4.0
    """Length of ``motion`` (and of ``test_motion``), seconds."""
    frames: int = 20
    """Frames taken evenly from ``motion``; every ``every``-th trains, the others test."""
    every: int = 2
    test_motion: str = "squat"
    """Procedural motion of the extrapolation test frames (never seen in training)."""
    test_frames: int = 4
    test_keep: int | None = None
    """Scan only this many frames of each test set (``fite synth --test-keep``): the evenly spaced ones
    that the evaluation's ``frames`` measures, so no test frame is scanned that nothing reads."""
    calibration: int = 0
    """Training frames held in the a-pose calibration pose (``fite synth --calibration N``): with 4,
    the cpu-small skirt template's IoU with the canonical ground truth went 0.833 → 0.948 (1: 0.905).
    The demo takes none: its 6×128 template and 3-minute avatar got worse on the long dress with
    them (test Chamfer ×1e5 3.0 → 3.9 with 4, 6.3 with 1; 4 also put synth and train over budget)."""
    poisson_depth: int = 8
    points: int = 40_000
    """Points sampled on every closed scan."""
    views: int = 32
    pixel_mm: float = 4.0
    workers: int = 2


@dataclass(frozen=True)
class EvaluationSettings:
    """Paper-protocol evaluation (method §5) of the demo's test splits."""

    frames: int | None = 4
    """Test frames per subject and split (evenly spaced; None: all)."""
    poisson_depth: int = 9
    samples: int = 200_000
    splits: tuple[str, ...] = ("test", "extrapolation")


@dataclass(frozen=True)
class FiteConfig:
    """Every setting of a fite run, per stage."""

    preset: str
    synth: SynthSettings = field(default_factory=SynthSettings)
    skinning: SkinningConfig = field(default_factory=SkinningConfig)
    template_preset: str = "paper"
    template: template_config.TemplateConfig = field(default_factory=template_config.TemplateConfig)
    avatar_preset: str = "paper"
    avatar: avatar_config.AvatarConfig = field(default_factory=avatar_config.AvatarConfig)
    evaluation: EvaluationSettings = field(default_factory=EvaluationSettings)
    budget_minutes: dict[str, float] = field(default_factory=dict)
    """Time budget per stage (minutes on 2 cores); empty: no budget."""

    def validate(self) -> FiteConfig:
        """Raise ConfigError for inconsistent settings; returns self."""
        self.template.validate()
        self.avatar.validate()
        self.skinning.validate()
        if not self.synth.outfits:
            raise ConfigError(f"preset {self.preset!r}: synth.outfits is empty; expected at least one")
        keep, ev = self.synth.test_keep, self.evaluation.frames
        if keep is not None and (ev is None or ev > keep):
            raise ConfigError(f"preset {self.preset!r}: synth.test_keep {keep} scans fewer test frames than "
                              f"evaluation.frames {ev} measures")
        if self.synth.frames < self.synth.every:
            raise ConfigError(f"preset {self.preset!r}: synth.frames {self.synth.frames} leaves no test "
                              f"frame with every={self.synth.every}")
        unknown = set(self.budget_minutes) - set(STAGES)
        if unknown:
            raise ConfigError(f"preset {self.preset!r}: budget for unknown stage(s) {sorted(unknown)}; "
                              f"expected {', '.join(STAGES)}")
        return self

    @property
    def budget_total(self) -> float:
        return float(sum(self.budget_minutes.values()))


def _stage_presets(template: str, avatar: str) -> dict:
    return {"template_preset": template, "template": template_config.preset(template),
            "avatar_preset": avatar, "avatar": avatar_config.preset(avatar)}


def tiny() -> FiteConfig:
    """CI smoke test: 3 outfits × 6 frames at Poisson depth 6, 32³ skinning, seconds per stage.

    ``body`` assumes anny's cache is warm (the test suite builds it before this test); a cold build
    adds about a minute."""
    return FiteConfig(
        preset="tiny",
        synth=SynthSettings(seconds=2.0, frames=6, test_frames=2, test_keep=1, poisson_depth=6,
                            points=6000, views=16, pixel_mm=8.0),
        skinning=SkinningConfig(resolution=32),
        **_stage_presets("smoke", "smoke"),
        evaluation=EvaluationSettings(frames=1, poisson_depth=7, samples=20_000),
        budget_minutes={"body": 0.3, "synth": 0.8, "skinning": 0.1, "template": 0.6, "train": 0.4,
                        "animate": 0.2, "evaluate": 0.4, "report": 0.1},
    )


def demo() -> FiteConfig:
    """The main job: 3 outfits × 20 walking frames + 4 squat frames, ≤ 15 min on 2 cores.

    Measured on the 2-core machine (warm anny cache): body 0.1 (cold build ≈ 1.1), synth 3.8, skinning
    0.15, templates 3 × 0.4 at 600 steps (now 1800: ≈ 3 × 1), training 2.6, animation 0.2, evaluation
    2 × 1.3 at 3 frames (now 2), report 0.01 minutes."""
    return FiteConfig(
        preset="demo",
        synth=SynthSettings(frames=20, test_frames=4, test_keep=2, poisson_depth=8, points=20_000),
        skinning=SkinningConfig(resolution=128),
        **_stage_presets("demo", "demo"),
        evaluation=EvaluationSettings(frames=2, poisson_depth=8, samples=100_000),
        budget_minutes={"body": 1.3, "synth": 4.0, "skinning": 0.3, "template": 3.5, "train": 3.0,
                        "animate": 0.5, "evaluate": 2.0, "report": 0.1},
    )


def cpu_small() -> FiteConfig:
    """The stage issues' CPU settings: 60 frames per outfit, 128³ skinning, cpu-small stages."""
    return FiteConfig(
        preset="cpu-small",
        synth=SynthSettings(frames=60, test_frames=10, calibration=4, poisson_depth=8),
        skinning=SkinningConfig(resolution=128),
        **_stage_presets("cpu-small", "cpu-small"),
        evaluation=EvaluationSettings(frames=None, poisson_depth=9),
    )


def paper() -> FiteConfig:
    """The published settings (256³ skinning, 8000 template steps, 401 avatar epochs); for a GPU."""
    return FiteConfig(
        preset="paper",
        synth=SynthSettings(frames=120, test_frames=30, calibration=4, poisson_depth=9),
        skinning=SkinningConfig(resolution=256),
        **_stage_presets("paper", "paper"),
        evaluation=EvaluationSettings(frames=None, poisson_depth=9),
    )


PRESETS = {"tiny": tiny, "demo": demo, "cpu-small": cpu_small, "paper": paper}


def preset(name: str) -> FiteConfig:
    """The named preset, validated; ConfigError for an unknown name."""
    if name not in PRESETS:
        raise ConfigError(f"preset {name!r}: expected one of {', '.join(PRESETS)}")
    return PRESETS[name]().validate()


def to_dict(cfg: FiteConfig) -> dict:
    """Plain data (tuples as lists) for YAML/JSON records."""

    def plain(x):
        if isinstance(x, dict):
            return {k: plain(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [plain(v) for v in x]
        return x

    return plain(dataclasses.asdict(cfg))
