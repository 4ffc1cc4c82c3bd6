"""Motion settings as text: a BVH file, a motion ``.npz``, a procedural ``NAME[:SECONDS]``, or such parts
joined by ``+``. Plain string work, so the demo's orchestration reads settings without importing torch."""

from __future__ import annotations

from pathlib import Path

from fite.errors import ConfigError

__all__ = ["PART_SEPARATOR", "is_motion_file", "motion_parts", "motion_label", "split_seconds"]

PART_SEPARATOR = "+"


def is_motion_file(motion: str) -> bool:
    """Whether a motion setting (or part) names a file (BVH or motion npz) rather than a procedural motion."""
    return str(motion).lower().endswith((".bvh", ".npz"))


def motion_parts(motion: str) -> list[str]:
    """The parts of a motion setting: ``"walk+a.bvh"`` -> ``["walk", "a.bvh"]``. A setting that names an
    existing file stays whole even if its name has a ``+``."""
    text = str(motion)
    if Path(text).is_file() or PART_SEPARATOR not in text:
        return [text]
    parts = [p.strip() for p in text.split(PART_SEPARATOR)]
    if any(not p for p in parts):
        raise ConfigError(f"motion {text!r}: an empty part between '{PART_SEPARATOR}'; expected "
                          f"PART{PART_SEPARATOR}PART with each part a .bvh, a motion .npz or a procedural name")
    return parts


def motion_label(motion: str) -> str:
    """A file-name-safe label of a motion setting: the stems of its parts joined by ``+``."""
    return PART_SEPARATOR.join(Path(p).stem if is_motion_file(p) else split_seconds(p)[0]
                               for p in motion_parts(motion))


def split_seconds(part: str) -> tuple[str, float | None]:
    """``"range-of-motion:22.5"`` -> ``("range-of-motion", 22.5)``; a part without ``:S`` -> (part, None)."""
    name, sep, tail = part.rpartition(":")
    if not sep or is_motion_file(part):
        return part, None
    try:
        seconds = float(tail)
    except ValueError:
        raise ConfigError(f"motion part {part!r}: expected NAME or NAME:SECONDS with a number of seconds") from None
    if not (seconds > 0 and seconds != float("inf")):
        raise ConfigError(f"motion part {part!r}: seconds must be a positive number")
    return name, seconds
