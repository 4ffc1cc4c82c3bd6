"""Compact storage of skinning fields: error bounds, provenance, refusal of mismatches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fite.errors import DataError
from fite.skinning.field import SkinningField
from fite.skinning.io import decode_field, encode_field, load_skinning_field, save_skinning_field


def _smooth_field(R: int = 64) -> tuple[SkinningField, np.ndarray]:
    """A smooth 4-channel partition of unity with sharp transitions near a sphere of radius 0.3."""
    t = (np.arange(R) + 0.5) / R * 2 - 1  # cube [-1, 1]
    z, y, x = np.meshgrid(t, t, t, indexing="ij")
    r = np.sqrt(x**2 + y**2 + z**2)
    sharp = np.exp(-(((r - 0.3) / 0.08) ** 2))
    logits = np.stack([3 * x, 3 * y, -3 * x + 8 * sharp * np.sin(6 * z), 2 * z])
    w = np.exp(logits - logits.max(0))
    w = (w / w.sum(0)).astype(np.float32)
    field = SkinningField(
        grid=torch.from_numpy(w),
        bbox=torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], dtype=torch.float64) / 1.1,
        canonical_pose=torch.zeros(4, 3, dtype=torch.float64), body_hash="abc",
        leg_angle_deg=15.0, joint_names=("pelvis", "a", "b", "c"),
    )
    d = np.random.default_rng(0).standard_normal((5000, 3))
    return field, 0.3 * d / np.linalg.norm(d, axis=1, keepdims=True)


def test_encode_decode_error_bounds():
    field, surf = _smooth_field()
    arrays = encode_field(field, surf)
    dec = SkinningField(**{**field.__dict__, "grid": torch.from_numpy(decode_field(arrays, 64))})
    rng = np.random.default_rng(1)
    d = rng.standard_normal((100_000, 3))
    near = surf[rng.integers(0, len(surf), 100_000)] + 0.1 * rng.uniform(0, 1, (100_000, 1)) * (
        d / np.linalg.norm(d, axis=1, keepdims=True))
    anywhere = rng.uniform(-1, 1, (100_000, 3))
    for pts, bound in ((near, 1e-3), (anywhere, 1e-2)):
        x = torch.from_numpy(pts)
        err = (dec.query(x) - field.query(x)).abs().max().item()
        assert err <= bound, (bound, err)
    nb = 8**3
    assert 0 < len(arrays["bricks"]) < nb  # some bricks stay coarse: the storage is compact


def test_save_load_round_trip_and_refusals(tmp_path, tiny):
    field, surf = _smooth_field()
    field = SkinningField(**{**field.__dict__, "body_hash": tiny.hash})
    path = tmp_path / "skinning.npz"
    info = save_skinning_field(path, field, surf, settings={"resolution": 64})
    assert info["bytes"] < field.grid.numel() * 4
    loaded = load_skinning_field(path, body=tiny, leg_angle_deg=15.0)
    assert loaded.grid.shape == field.grid.shape and loaded.body_hash == tiny.hash
    np.testing.assert_allclose(loaded.bbox.numpy(), field.bbox.numpy())
    np.testing.assert_allclose(loaded.canonical_pose.numpy(), field.canonical_pose.numpy())
    with pytest.raises(DataError, match="leg_angle_deg"):
        load_skinning_field(path, leg_angle_deg=30.0)
    other = type(tiny)(**{**{k: getattr(tiny, k) for k in (
        "vertices", "faces", "weights", "joints", "parents", "joint_names", "tpose")},
        "vertices": tiny.vertices * 1.01})
    with pytest.raises(DataError, match="body_hash") as e:
        load_skinning_field(path, body=other)
    assert "\n" not in str(e.value)
    with pytest.raises(DataError, match="not found"):
        load_skinning_field(tmp_path / "missing.npz")
