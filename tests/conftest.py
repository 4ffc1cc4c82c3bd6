"""Shared fixtures: small synthetic bodies, an RNG, and the embedded Anny body built once per run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fite import runtime
from fite.testing import smpl_like_body, tiny_body

runtime.setup()

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def tiny():
    return tiny_body()


@pytest.fixture(scope="session")
def smpl_like():
    return smpl_like_body()


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data folder {SHARED_DATA} is absent")
    return SHARED_DATA


@pytest.fixture(scope="session")
def anny_build():
    """The embedded default body (Anny adult), built once per test run (cached under .cache/anny)."""
    from fite.body.anny import build_anny

    return build_anny()


@pytest.fixture(scope="session")
def anny_body(anny_build):
    return anny_build.body
