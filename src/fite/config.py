"""One configuration for a whole fite run (``FiteConfig``) and its presets with time budgets.

Each stage owns its typed settings and presets (``fite.skinning.config``, ``fite.template.config``,
``fite.avatar.config``); ``FiteConfig`` composes the stage configs of one preset name with the
data-generation and evaluation settings that ``fite demo`` needs. The preset names are one vocabulary
for every command (``fite._util.stage_args.PRESET_NAMES``):

- ``tiny``: the CI smoke test (≤ 3 min on 2 cores, Anny's cold build included);
- ``demo``: the README's main job (≤ 15 min on 2 cores, excluding ``pip install``);
- ``cpu-small``: 2-core CPU quality (hours for the whole demo);
- ``paper``: the published settings (a GPU; days on a CPU).

``fite demo`` writes the resolved config to the run's ``demo.yaml`` and hands that file to every
stage's command as ``--config``, so the file is what runs. ``budget_minutes`` is the per-stage time
budget the demo is measured against.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from fite._util.settings import to_plain
from fite.avatar import config as avatar_config
from fite.errors import ConfigError
from fite.skinning import config as skinning_config
from fite.skinning.config import SkinningConfig
from fite.template import config as template_config

__all__ = ["SynthSettings", "EvaluationSettings", "FiteConfig", "PRESETS", "preset", "to_dict"]

STAGES = ("body", "synth", "skinning", "template", "train", "animate", "evaluate", "baselines", "report")
"""The demo's stages, in order."""


BASELINES = ("pop", "snarf", "scanimate")
"""Methods the demo can train beside fite (``FiteConfig.baselines``)."""


@dataclass(frozen=True)
class SynthSettings:
    """The demo's synthetic subjects: one per outfit, all on the same body and motion."""

    outfits: tuple[str, ...] = ("tights", "skirt", "long-dress")
    motion: str = "walk"
    """Motion of the training and interpolation-test frames: a procedural name (``NAME`` or
    ``NAME:SECONDS``), a BVH file (e.g. a CMU sequence, retargeted to the body), or such parts joined by
    ``+`` and played in order; why the walk and not the range of motion: docs/unseen-motions.md."""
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
    """Training frames held in the a-pose calibration pose (``fite synth --calibration N``); they help
    the cpu-small templates and hurt the demo's short runs (docs/presets.md)."""
    poisson_depth: int = 8
    points: int = 40_000
    """Points sampled on every closed scan."""
    views: int = 32
    pixel_mm: float = 4.0
    workers: int = 2
    physics: bool = False
    """Simulate the loose garments with newton (``fite synth --physics``; ``pip install fite[physics]``)."""
    fabric: str = "cotton"
    """The simulated cloth's material (``fite synth --fabric``), when ``physics`` is on."""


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
    template: template_config.TemplateConfig = field(default_factory=template_config.TemplateConfig)
    avatar: avatar_config.AvatarConfig = field(default_factory=avatar_config.AvatarConfig)
    evaluation: EvaluationSettings = field(default_factory=EvaluationSettings)
    baselines: tuple[str, ...] = ()
    """Baseline methods trained on the same subjects, data and budget as fite and evaluated beside it
    (``pop``, ``snarf``, ``scanimate``); off by default: the ``baselines`` stage's time is outside the budget."""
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
        if abs(self.skinning.leg_angle_deg - self.avatar.leg_angle_deg) > 1e-9:
            raise ConfigError(f"preset {self.preset!r}: skinning.leg_angle_deg {self.skinning.leg_angle_deg} "
                              f"differs from avatar.leg_angle_deg {self.avatar.leg_angle_deg}; expected one "
                              "canonical pose")
        if self.synth.frames < self.synth.every:
            raise ConfigError(f"preset {self.preset!r}: synth.frames {self.synth.frames} leaves no test "
                              f"frame with every={self.synth.every}")
        unknown_methods = set(self.baselines) - set(BASELINES)
        if unknown_methods:
            raise ConfigError(f"preset {self.preset!r}: baselines {sorted(unknown_methods)}; expected some "
                              f"of {', '.join(BASELINES)}")
        unknown = set(self.budget_minutes) - set(STAGES)
        if unknown:
            raise ConfigError(f"preset {self.preset!r}: budget for unknown stage(s) {sorted(unknown)}; "
                              f"expected {', '.join(STAGES)}")
        return self

    @property
    def budget_total(self) -> float:
        return float(sum(self.budget_minutes.values()))


def _stage_presets(name: str) -> dict:
    """The stage configs of preset ``name``: one name means the same in every stage."""
    return {"skinning": skinning_config.preset(name), "template": template_config.preset(name),
            "avatar": avatar_config.preset(name)}


def tiny() -> FiteConfig:
    """CI smoke test: 3 outfits × 6 frames at Poisson depth 6, 32³ skinning, seconds per stage.

    ``body`` assumes anny's cache is warm (the test suite builds it before this test); a cold build
    adds about a minute."""
    return FiteConfig(
        preset="tiny",
        synth=SynthSettings(seconds=2.0, frames=6, test_frames=2, test_keep=1, poisson_depth=6,
                            points=6000, views=16, pixel_mm=8.0),
        **_stage_presets("tiny"),
        evaluation=EvaluationSettings(frames=1, poisson_depth=7, samples=20_000),
        budget_minutes={"body": 0.3, "synth": 0.8, "skinning": 0.1, "template": 0.6, "train": 0.4,
                        "animate": 0.2, "evaluate": 0.4, "report": 0.1},
    )


def demo() -> FiteConfig:
    """The main job: 3 outfits × 20 walking frames + 4 squat frames, ≤ 15 min on 2 cores (stage
    times per machine: docs/demo-speed.md)."""
    return FiteConfig(
        preset="demo",
        synth=SynthSettings(frames=20, test_frames=4, test_keep=2, poisson_depth=8, points=20_000),
        **_stage_presets("demo"),
        evaluation=EvaluationSettings(frames=2, poisson_depth=8, samples=100_000),
        budget_minutes={"body": 1.3, "synth": 4.0, "skinning": 0.3, "template": 3.5, "train": 3.0,
                        "animate": 0.5, "evaluate": 2.0, "report": 0.1},
    )


def cpu_small() -> FiteConfig:
    """2-core CPU quality: 60 frames per outfit, 128³ skinning, the cpu-small stage presets."""
    return FiteConfig(
        preset="cpu-small",
        synth=SynthSettings(frames=60, test_frames=10, calibration=4, poisson_depth=8),
        **_stage_presets("cpu-small"),
        evaluation=EvaluationSettings(frames=None, poisson_depth=9),
    )


def paper() -> FiteConfig:
    """The published settings (256³ skinning, 8000 template steps, 401 avatar epochs); for a GPU."""
    return FiteConfig(
        preset="paper",
        synth=SynthSettings(frames=120, test_frames=30, calibration=4, poisson_depth=9),
        **_stage_presets("paper"),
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
    return to_plain(cfg)
