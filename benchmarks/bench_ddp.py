"""Stage 2 on several ranks: throughput of `fite train --nproc 2` (2 ranks × 1 thread, gloo) against one
process with 2 threads, on the same subjects, settings and global batch.

Subjects: two synthetic point subjects of the SMPL-like test body (``fite.testing.write_point_subject``,
5000 scan points per frame, 8 training frames), stand-in templates, the ``demo`` avatar settings
(64² posmaps, 10k points, batch 4) for ``--epochs`` epochs. Time: ``report/train.json``'s training
seconds (the loop only: no process start, imports or subject loading) → steps/s.

    python benchmarks/bench_ddp.py [--epochs 6] [--out /tmp/bench_ddp]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _common import print_header, row  # noqa: E402

from fite import testing  # noqa: E402


def _train(run: Path, subjects: list[Path], epochs: int, extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "fite", "train", str(run), "--subjects", *map(str, subjects), "--stand-in",
           "--preset", "demo", "--epochs", str(epochs), "--set", "checkpoint_every=1000", "--no-progress",
           "--fresh", *extra]
    subprocess.run(cmd, check=True, capture_output=True)
    return json.loads((run / "report" / "train.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    root = a.out or Path(tempfile.mkdtemp(prefix="bench_ddp_"))
    body = testing.smpl_like_body()
    subjects = [testing.write_point_subject(root / "data" / n, body, num_train=8, num_test=1, seed=s,
                                            offset=0.02, points=5000) for s, n in ((1, "a"), (2, "b"))]
    one = _train(root / "one", subjects, a.epochs, ["--threads", "2"])
    two = _train(root / "two", subjects, a.epochs, ["--nproc", "2"])
    print_header()
    s1, s2 = one["train_seconds"], two["train_seconds"]
    print(row("ddp", "1 process x 2 threads", f"{one['steps']} steps", "cpu", s1 / one["steps"], 4, None))
    print(row("ddp", "2 ranks x 1 thread (gloo)", f"{two['steps']} steps", "cpu", s2 / two["steps"], 4,
              s1 / one["steps"]))


if __name__ == "__main__":
    main()
