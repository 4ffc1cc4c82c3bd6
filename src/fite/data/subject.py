"""A subject folder: ``body.npz``, ``{train,test}/<frame>.npz``, ``subject.json`` and ``fite/`` artefacts.

Frames are listed lazily (sorted by name) and read on demand, so a large dataset costs nothing until
it is used.
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

from fite._util.io import atomic_write
from fite.body import SkinnedBody
from fite.data.frame import POSE_FIELDS, ScanFrame, read_frame
from fite.data.layout import SPLITS
from fite.errors import DataError

INFO_FILE = "subject.json"


class Subject:
    """Lazy view of ``data/<subject>/``.

    Args:
        root: the subject folder.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"{self.root}: subject folder not found")

    @property
    def name(self) -> str:
        return self.root.name

    @property
    def body_path(self) -> Path:
        return self.root / "body.npz"

    @property
    def artefact_dir(self) -> Path:
        """``data/<subject>/fite/``: skinning field, template and other stage outputs."""
        return self.root / "fite"

    @property
    def skinning_path(self) -> Path:
        """Stage 0's output, the diffused skinning field."""
        return self.artefact_dir / "skinning.npz"

    @property
    def template_path(self) -> Path:
        """Stage 1's output, the canonical template (published keys)."""
        return self.artefact_dir / "template.npz"

    @property
    def template_run_dir(self) -> Path:
        """Stage 1's checkpoints, ``log.jsonl`` and ``loss.png``."""
        return self.artefact_dir / "template_run"

    @functools.cached_property
    def body(self) -> SkinnedBody:
        if not self.body_path.is_file():
            raise DataError(f"{self.body_path}: file not found; every subject needs its body.npz")
        return SkinnedBody.load(self.body_path)

    @property
    def num_joints(self) -> int | None:
        """The body's joint count, which every frame's pose must have; None without a body.npz."""
        return self.body.num_joints if self.body_path.is_file() else None

    @property
    def info(self) -> dict:
        """Contents of ``subject.json`` (split record, source, outfit...), {} when absent."""
        path = self.root / INFO_FILE
        if not path.is_file():
            return {}
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise DataError(f"{path}: not valid JSON ({e})") from e

    def write_info(self, info: dict) -> None:
        with atomic_write(self.root / INFO_FILE, "w") as f:
            json.dump(info, f, indent=2, sort_keys=True)

    def splits(self) -> list[str]:
        return [s for s in SPLITS if (self.root / s).is_dir()]

    def frame_paths(self, split: str) -> list[Path]:
        """Sorted frame files of a split (empty when the split folder is absent)."""
        if split not in SPLITS:
            raise DataError(
                f"{self.root}: unknown split {split!r}; expected one of {', '.join(SPLITS)}"
            )
        folder = self.root / split
        return sorted(folder.glob("*.npz")) if folder.is_dir() else []

    def read(
        self, split: str, index: int | str, *, needs: Iterable[str] = POSE_FIELDS
    ) -> ScanFrame:
        """Frame ``index`` (position in the sorted list, or the frame name) of a split.

        Raises:
            DataError: an unknown split, a frame out of range, or an unreadable frame.
            ShapeError: a pose for another joint count than the body's (see :func:`read_frame`).
        """
        paths = self.frame_paths(split)
        if isinstance(index, str):
            path = self.root / split / f"{index}.npz"
        else:
            if not -len(paths) <= index < len(paths):
                raise DataError(
                    f"{self.root / split}: frame {index} out of range ({len(paths)} frames)"
                )
            path = paths[index]
        return read_frame(path, needs=tuple(needs), num_joints=self.num_joints)

    def iter_frames(self, split: str, *, needs: Iterable[str] = POSE_FIELDS) -> Iterator[ScanFrame]:
        """The split's frames in sorted order, each checked as :meth:`read` does."""
        for path in self.frame_paths(split):
            yield read_frame(path, needs=tuple(needs), num_joints=self.num_joints)

    def __repr__(self) -> str:
        counts = ", ".join(f"{s}={len(self.frame_paths(s))}" for s in SPLITS)
        return f"Subject({str(self.root)!r}, {counts})"
