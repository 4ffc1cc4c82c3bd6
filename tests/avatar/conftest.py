"""Tiny avatar subjects: a small body saved as body.npz with a few posed frames sampled on it."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from fite.testing import avatar_config as tiny
from fite.testing import smpl_like_body, write_point_subject


def make_subject(root: Path, body, *, num_train: int = 4, num_test: int = 2, seed: int = 0,
                 offset: float = 0.0) -> Path:
    """Write ``root/body.npz`` and frames whose scans are the posed body, pushed out by ``offset``."""
    return write_point_subject(root, body, num_train=num_train, num_test=num_test, seed=seed, offset=offset)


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
    import numba

    from fite import runtime

    n, m = torch.get_num_threads(), numba.get_num_threads()
    runtime.set_threads(1)  # torch and numba: a numba kernel would otherwise reset torch's count
    yield
    torch.set_num_threads(n)
    numba.set_num_threads(m)


@pytest.fixture
def pushed_avatar(monkeypatch):
    """``pushed_avatar(push=0.01)`` makes the avatar its base output pushed ``push`` metres along its
    normals, in ``predict`` wherever evaluation calls it. Four training steps leave a tiny avatar's
    normals random, so its Poisson meshes are open and every frame would be skipped; this stand-in is
    measurable and, as the tiny scans are the body pushed out by 1 cm (a) and 3 cm (b), it beats the base."""
    from fite.avatar import animate, evaluate

    real = animate.predict

    def push_by(push: float = 0.01) -> None:
        def predict(model, g, sd, poses, transl, *, batch_size=4, base=False):
            out = real(model, g, sd, poses, transl, batch_size=batch_size, base=True)
            return out if base else animate.Prediction(out.x + push * out.n, out.n)

        monkeypatch.setattr(animate, "predict", predict)
        monkeypatch.setattr(evaluate, "predict", predict)

    return push_by
