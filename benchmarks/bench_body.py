"""Posing the embedded Anny body: batched FK + LBS (batch 64) vs a per-frame loop, ms per frame."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _common import print_header, row, time_median  # noqa: E402

from fite import runtime  # noqa: E402
from fite.testing import random_pose  # noqa: E402


def main() -> None:
    runtime.setup()
    from fite.body.anny import default_body

    body = default_body().to(dtype=torch.float32)
    B = 64
    poses = random_pose(body.num_joints, batch=B, scale=0.5).float()
    transl = torch.zeros(B, 3)

    def batched():
        return body.posed_vertices(poses, transl)

    def per_frame():
        return [body.posed_vertices(poses[b], transl[b]) for b in range(B)]

    t_loop = time_median(per_frame, repeats=5)
    t_batch = time_median(batched, repeats=5)
    size = f"B={B} V={body.num_vertices}"
    print_header()
    print(row("body", "pose per-frame loop (naive)", size, "cpu", t_loop / B, 1, None))
    print(row("body", "pose batched FK+LBS", size, "cpu", t_batch / B, 1, t_loop / B))


if __name__ == "__main__":
    main()
