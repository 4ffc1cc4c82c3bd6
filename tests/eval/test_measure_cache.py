"""The measurement cache: keys change with every input, hits return what was measured, and a frame
whose measurements are all stored is not meshed again."""

from __future__ import annotations

import numpy as np
import pytest

from fite.avatar import animate
from fite.errors import MeshError
from fite.eval import MeasureCache, measure_key
from fite.geometry import poisson as poisson_module
from fite.geometry.poisson import PoissonSettings

SETTINGS = {"poisson": {"depth": 6}, "num_samples": 2000, "rng": 0}


def _sphere_points(n: int, radius: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return (radius * d).astype(np.float32), d.astype(np.float32)


def test_key_changes_with_every_input():
    gt, xn = _sphere_points(500, 0.3, 0), _sphere_points(500, 0.31, 1)
    k = measure_key("points", gt, xn, SETTINGS)
    assert k == measure_key("points", tuple(a.copy() for a in gt), tuple(a.copy() for a in xn), dict(SETTINGS))
    moved = xn[0].copy()
    moved[7, 2] += 1e-6
    others = [
        measure_key("mesh", gt, xn, SETTINGS),
        measure_key("points", gt, (moved, xn[1]), SETTINGS),
        measure_key("points", gt, (xn[0].astype(np.float64), xn[1]), SETTINGS),
        measure_key("points", gt, (xn[0].reshape(-1, 1), xn[1]), SETTINGS),
        measure_key("points", xn, gt, SETTINGS),  # ground truth and measured swapped
        measure_key("points", (gt[0],), (gt[1], *xn), SETTINGS),  # same bytes, other grouping
        measure_key("points", gt, xn, {**SETTINGS, "num_samples": 2001}),
        measure_key("points", gt, xn, {**SETTINGS, "poisson": {"depth": 7}}),
    ]
    assert len({k, *others}) == len(others) + 1


def test_store_round_trip_and_bad_entries(tmp_path):
    store = MeasureCache(tmp_path)
    key = "ab" + "0" * 62
    assert store.get(key) is None
    store.put(key, 1.25e-5, 0.93)
    assert store.get(key) == (1.25e-5, 0.93)
    path = tmp_path / "ab" / f"{key}.json"
    path.write_text("{not json")
    assert store.get(key) is None  # unreadable: measured again, not an error
    store.put("cd" + "0" * 62, float("nan"), 0.5)
    assert store.get("cd" + "0" * 62) is None and not (tmp_path / "cd").exists()


def _job() -> dict:
    return {"subject": "s", "frame": "00000", "gt": _sphere_points(4000, 0.3, 0),
            "methods": {"": _sphere_points(4000, 0.305, 1)}, "base": _sphere_points(4000, 0.32, 2)}


@pytest.fixture
def poisson_calls(monkeypatch) -> list[int]:
    """Poisson replaced by the sphere through the points (the numbers need a mesh, not Poisson's); the
    list holds the point count of every call."""
    import trimesh

    calls: list[int] = []

    def sphere_mesh(points, normals, settings=None):
        calls.append(len(points))
        if not np.linalg.norm(normals, axis=1).any():
            raise MeshError("no oriented points")
        m = trimesh.creation.icosphere(subdivisions=4, radius=float(np.linalg.norm(points, axis=1).mean()))
        return np.asarray(m.vertices), np.asarray(m.faces)

    monkeypatch.setattr(poisson_module, "closed_poisson_mesh", sphere_mesh)
    return calls


def test_measure_frame_reads_what_it_stored(tmp_path, poisson_calls):
    kw = {"num_samples": 5000, "seed": 0, "poisson": PoissonSettings(depth=6, full_depth=5)}
    plain = animate.measure_frame(_job(), **kw)
    first = animate.measure_frame(_job(), cache=str(tmp_path), **kw)
    assert first == plain  # same numbers with and without the store
    assert first["chamfer"] < first["chamfer_base"]  # the 5 mm sphere is closer than the 2 cm one
    assert len(list(tmp_path.glob("*/*.json"))) == 2
    assert poisson_calls == [4000] * 6

    poisson_calls.clear()
    assert animate.measure_frame(_job(), cache=str(tmp_path), **kw) == first
    assert poisson_calls == []  # every measurement stored: nothing meshed

    job = _job()
    job["methods"]["pop"] = _sphere_points(4000, 0.31, 3)
    both = animate.measure_frame(job, cache=str(tmp_path), **kw)
    assert poisson_calls == [4000, 4000]  # the ground truth and the new method only
    assert {k: both[k] for k in first} == first
    assert both["chamfer"] < both["chamfer_pop"] < both["chamfer_base"]

    poisson_calls.clear()
    other = animate.measure_frame(_job(), cache=str(tmp_path), **{**kw, "num_samples": 6000})
    assert len(poisson_calls) == 3 and other != first  # other settings: measured again


def test_failed_mesh_is_none_and_not_stored(tmp_path, poisson_calls):
    job = _job()
    job["base"] = (np.zeros((3, 3), np.float32), np.zeros((3, 3), np.float32))  # no surface
    assert animate.measure_frame(job, num_samples=2000, cache=str(tmp_path)) is None
    assert len(list(tmp_path.glob("*/*.json"))) <= 1  # at most the avatar's, measured before the base failed
    real = animate.measure_frame(_job(), num_samples=2000, cache=str(tmp_path))
    assert real is not None and len(list(tmp_path.glob("*/*.json"))) == 2
