"""Inputs at the documented scale limits stay within a stated memory bound (docs/reliability.md)."""

from __future__ import annotations

import tracemalloc

import numpy as np

from fite.data import ScanFrame, read_frame, write_frame
from fite.motion.bvh import read_bvh


def _peak_bytes(fn) -> tuple[object, int]:
    tracemalloc.start()
    try:
        out = fn()
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_a_million_point_scan_reads_in_twice_its_size(tmp_path):
    rng = np.random.default_rng(0)
    n = 1_000_000
    pc = rng.normal(size=(n, 3)).astype(np.float32)
    normals = (pc / np.linalg.norm(pc, axis=1, keepdims=True)).astype(np.float32)
    write_frame(tmp_path / "f.npz", ScanFrame(np.zeros((24, 3)), np.zeros(3), scan_pc=pc, scan_n=normals))
    fr, peak = _peak_bytes(lambda: read_frame(tmp_path / "f.npz", needs=("pose", "transl", "scan_pc", "scan_n")))
    assert fr.scan_pc.shape == (n, 3)
    assert peak < 2 * (pc.nbytes + normals.nbytes), f"peak {peak / 1e6:.1f} MB"


def test_a_2000_frame_bvh_reads_within_16_times_its_size(tmp_path):
    names = ["Hips", "LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg", "Spine", "Head"]
    parents = [None, "Hips", "LeftUpLeg", "Hips", "RightUpLeg", "Hips", "Spine"]

    def block(i: int, depth: int) -> list[str]:
        pad = "  " * depth
        chan = ("CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation" if i == 0
                else "CHANNELS 3 Zrotation Yrotation Xrotation")
        out = [f"{pad}{'ROOT' if i == 0 else 'JOINT'} {names[i]}", f"{pad}{{", f"{pad}  OFFSET 0 -3 0", f"{pad}  {chan}"]
        kids = [k for k, p in enumerate(parents) if p == names[i]]
        for k in kids:
            out += block(k, depth + 1)
        if not kids:
            out += [f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET 0 -1 0", f"{pad}  }}"]
        return out + [f"{pad}}}"]

    frames = 2000
    values = np.random.default_rng(1).uniform(-30, 30, size=(frames, 6 + 3 * (len(names) - 1)))
    rows = "\n".join(" ".join(f"{v:.4f}" for v in r) for r in values)
    text = "HIERARCHY\n" + "\n".join(block(0, 0)) + f"\nMOTION\nFrames: {frames}\nFrame Time: 0.008333\n{rows}\n"
    path = tmp_path / "m.bvh"
    path.write_text(text)
    bvh, peak = _peak_bytes(lambda: read_bvh(path))
    assert bvh.num_frames == frames
    # Python line strings cost ~12x the text (measured 12.2x on the 2752-frame CMU 01_01 too).
    assert peak < 16 * len(text) + (1 << 20), f"peak {peak / 1e6:.1f} MB for a {len(text) / 1e6:.1f} MB file"
