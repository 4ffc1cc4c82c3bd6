"""Loss-curve PNGs of the training stages (matplotlib's Agg backend), written atomically."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from fite._util.deps import require
from fite._util.io import atomic_write


@contextlib.contextmanager
def loss_figure(path: str | os.PathLike, ncols: int = 1, *,
                figsize: tuple[float, float]) -> Iterator[list]:
    """The axes of a 1 × ``ncols`` figure at 100 dpi; on exit each gets a log y axis over ``step``
    and the figure is saved to ``path`` as a PNG."""
    require("matplotlib", feature="loss curves")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, ncols, figsize=figsize, dpi=100)
    axes = list(axes) if ncols > 1 else [axes]
    try:
        yield axes
        for ax in axes:
            ax.set_yscale("log")
            ax.set_xlabel("step")
        fig.tight_layout()
        with atomic_write(Path(path)) as f:
            fig.savefig(f, format="png")
    finally:
        plt.close(fig)
