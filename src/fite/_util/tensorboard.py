"""Optional TensorBoard scalars beside a stage's ``log.jsonl`` (the ``tensorboard`` package, an extra).

A stage that logs a record ``{"step": s, "total": ..., "lr": ...}`` to ``log.jsonl`` hands the same
record to :class:`ScalarLog`, which writes every other number in it as a scalar of that step, tag =
key. A resumed run starts its writer at the first step it will log (``first_step``): TensorBoard then
hides the events a killed run wrote after its last checkpoint, as ``truncate_log`` drops those lines.
"""

from __future__ import annotations

import os
from pathlib import Path

from fite._util.deps import require

__all__ = ["FEATURE", "require_tensorboard", "ScalarLog", "read_scalars"]

FEATURE = "--tensorboard (TensorBoard scalars)"


def require_tensorboard() -> None:
    """Raise MissingDependencyError (with the pip command) unless ``tensorboard`` imports; call early."""
    require("tensorboard", feature=FEATURE)


class ScalarLog:
    """TensorBoard event files under ``log_dir`` of the numbers in each ``log.jsonl`` record.

    Args:
        log_dir: the event files' folder (made if absent).
        first_step: the first step this writer will log; events of earlier writers at this step or
            later are purged from TensorBoard's view (a resumed run rewrites them).
    """

    def __init__(self, log_dir: str | os.PathLike, *, first_step: int = 1) -> None:
        require_tensorboard()
        from torch.utils.tensorboard import SummaryWriter

        self.log_dir = Path(log_dir)
        self._writer = SummaryWriter(str(self.log_dir), purge_step=int(first_step))

    def add(self, record: dict) -> None:
        """Write the record's numbers (bools and ``step`` left out) as scalars of ``record["step"]``."""
        step = int(record["step"])
        for key, value in record.items():
            if key != "step" and isinstance(value, (int, float)) and not isinstance(value, bool):
                self._writer.add_scalar(key, float(value), step)

    def flush(self) -> None:
        """Write pending events to disk (at a checkpoint, so a live TensorBoard sees them)."""
        self._writer.flush()

    def close(self) -> None:
        """Flush and close the event file."""
        self._writer.close()

    def __enter__(self) -> ScalarLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_scalars(log_dir: str | os.PathLike) -> dict[str, dict[int, float]]:
    """Every scalar TensorBoard shows of the event files under ``log_dir``: tag → step → value
    (float32, as stored; events a later writer purged are left out)."""
    require_tensorboard()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})  # 0: keep every event
    acc.Reload()
    return {tag: {int(e.step): float(e.value) for e in acc.Scalars(tag)} for tag in acc.Tags()["scalars"]}
