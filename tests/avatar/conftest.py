"""Tiny avatar subjects: a small body saved as body.npz with a few posed frames sampled on it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fite.avatar.config import tiny
from fite.data import ScanFrame, sample_surface, write_frame
from fite.testing import random_pose, smpl_like_body


def make_subject(root: Path, body, *, num_train: int = 4, num_test: int = 2, seed: int = 0,
                 offset: float = 0.0) -> Path:
    """Write ``root/body.npz`` and frames whose scans are the posed body, pushed out by ``offset``."""
    root.mkdir(parents=True, exist_ok=True)
    body.save(root / "body.npz")
    rng = np.random.default_rng(seed)
    f = body.faces.numpy()
    for split, count in (("train", num_train), ("test", num_test)):
        for i in range(count):
            pose = body.tpose.clone() + random_pose(body.num_joints, scale=0.3, rng=rng).reshape(-1, 3)
            pose[0] = 0.0
            v = body.posed_vertices(pose).numpy()
            s = sample_surface(v, f, 600, rng=rng)
            transl = rng.uniform(-0.2, 0.2, 3)
            pc = s.points + offset * s.normals + transl
            write_frame(root / split / f"{i:04d}.npz",
                        ScanFrame(pose.numpy(), transl, scan_pc=pc.astype(np.float32),
                                  scan_n=s.normals.astype(np.float32)))
    return root


@pytest.fixture(scope="session")
def avatar_body():
    return smpl_like_body()


@pytest.fixture
def tiny_subjects(tmp_path, avatar_body) -> list[Path]:
    return [make_subject(tmp_path / "data" / "a", avatar_body, seed=1, offset=0.01),
            make_subject(tmp_path / "data" / "b", avatar_body, seed=2, offset=0.03)]


@pytest.fixture
def subject_factory():
    """``make_subject`` as a fixture, so tests need not import this conftest by name."""
    return make_subject


@pytest.fixture
def tiny_cfg():
    return tiny()


@pytest.fixture(autouse=True)
def _fixed_threads():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
