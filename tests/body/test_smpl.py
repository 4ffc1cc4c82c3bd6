"""SMPL-family model files: restricted unpickling, npz, shape checks and body construction.

No SMPL file is shipped; every test writes a small synthetic file with the same keys and object
types (chumpy ``Ch`` objects from a throwaway fake module, a scipy csc regressor, a uint32 root).
"""

from __future__ import annotations

import contextlib
import os
import pickle
import struct
import sys
import types

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from fite.body.skinned_body import SMPL_JOINT_NAMES, SMPL_PARENTS
from fite.body.smpl import JOINT_NAMES, load_smpl_body, read_smpl_model
from fite.errors import BodyModelError

V, F, S = 60, 40, 10
ATOL = 1e-12  # float64 matrix products of O(1) values on 60 vertices


def _tree(J: int, rng) -> list[int]:
    return list(SMPL_PARENTS) if J == 24 else [-1] + [int(rng.integers(0, j)) for j in range(1, J)]


def _arrays(rng, J: int = 24) -> dict:
    w = rng.random((V, J))
    reg = rng.random((J, V)) * (rng.random((J, V)) < 0.2)
    reg[:, 0] += 0.1
    return {
        "v_template": rng.normal(size=(V, 3)),
        "shapedirs": rng.normal(size=(V, 3, S)) * 0.01,
        "posedirs": rng.normal(size=(V, 3, 9 * (J - 1))) * 0.01,
        "J_regressor": reg / reg.sum(1, keepdims=True),
        "weights": w / w.sum(1, keepdims=True),
        "kintree_table": np.array([[4294967295] + _tree(J, rng)[1:], list(range(J))], dtype=np.int64),
        "f": rng.integers(0, V, size=(F, 3)).astype(np.uint32),
        "J": rng.normal(size=(J, 3)),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


@contextlib.contextmanager
def _fake_chumpy():
    """Modules ``chumpy.ch`` (``Ch``), ``chumpy.ch_ops`` (``add``), ``chumpy.reordering`` (``Select``).

    They exist only while the block runs, so loading must work without chumpy.
    """
    names = ("chumpy", "chumpy.ch", "chumpy.ch_ops", "chumpy.reordering")
    mods = {n: types.ModuleType(n) for n in names}

    class Ch:
        def __init__(self, x):
            self.x, self._dirty_vars, self._cache = x, set(), {"r": None}

    class add:
        def __init__(self, a, b):
            self.a, self.b, self._dirty_vars = a, b, set()

    class Select:
        def __init__(self, a, idxs, preferred_shape):
            self.a, self.idxs, self.preferred_shape = a, idxs, preferred_shape

    for cls, mod in ((Ch, "chumpy.ch"), (add, "chumpy.ch_ops"), (Select, "chumpy.reordering")):
        cls.__module__, cls.__qualname__ = mod, cls.__name__
        setattr(mods[mod], cls.__name__, cls)
    saved = {n: sys.modules.get(n) for n in mods}
    sys.modules.update(mods)
    try:
        yield types.SimpleNamespace(Ch=Ch, add=add, Select=Select)
    finally:
        for n, m in saved.items():
            if m is None:
                sys.modules.pop(n, None)
            else:
                sys.modules[n] = m


def _write_pkl(path, arrays: dict, protocol: int = 2) -> None:
    data = dict(arrays)
    data["J_regressor"] = sp.csc_matrix(arrays["J_regressor"])
    with _fake_chumpy() as ch:
        data["shapedirs"] = ch.Ch(arrays["shapedirs"])
        data["v_template"] = ch.add(ch.Ch(arrays["v_template"] - 1.0), ch.Ch(np.ones((V, 3))))
        pd = arrays["posedirs"]
        perm = np.random.default_rng(0).permutation(pd.size)
        data["posedirs"] = ch.Select(ch.Ch(pd.ravel()[perm]), np.argsort(perm), pd.shape)
        path.write_bytes(pickle.dumps(data, protocol=protocol))
    assert "chumpy.ch" not in sys.modules


@pytest.fixture
def model_arrays(rng):
    return _arrays(rng)


@pytest.fixture
def pkl(tmp_path, model_arrays):
    path = tmp_path / "SMPL_FEMALE.pkl"
    _write_pkl(path, model_arrays)
    return path


def _check_equal(model, arrays, J=24):
    assert model.v_template.dtype == np.float64 and model.faces.dtype == np.int64
    np.testing.assert_allclose(model.v_template, arrays["v_template"], atol=ATOL)
    np.testing.assert_array_equal(model.shapedirs, arrays["shapedirs"])
    np.testing.assert_array_equal(model.posedirs, arrays["posedirs"])
    np.testing.assert_allclose(model.J_regressor, arrays["J_regressor"], atol=ATOL)
    np.testing.assert_allclose(model.weights, arrays["weights"], atol=ATOL)
    np.testing.assert_array_equal(model.faces, arrays["f"].astype(np.int64))
    assert model.parents.tolist() == [-1] + arrays["kintree_table"][0, 1:].tolist()
    assert model.parents.shape == (J,)


@pytest.mark.parametrize("protocol", [0, 2])
def test_pkl_with_chumpy_and_sparse_loads_without_chumpy(tmp_path, model_arrays, protocol):
    path = tmp_path / "model.pkl"
    _write_pkl(path, model_arrays, protocol)
    model = read_smpl_model(path)
    assert model.kind == "smpl" and model.path == str(path)
    _check_equal(model, model_arrays)
    assert "chumpy" not in sys.modules


def _py2_array_pickle(key: str, arr: np.ndarray) -> bytes:
    """A dict {key: arr} written the way Python 2 / numpy 1 pickled it: raw byte strings, numpy.core."""
    def binstring(b: bytes) -> bytes:
        return b"T" + struct.pack("<I", len(b)) + b

    dtype = (b"cnumpy\ndtype\n" + binstring(b"f8") + b"K\x00K\x01\x87R"
             + b"(K\x03" + binstring(b"<") + b"NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb")
    shape = b"(" + b"".join(b"K" + bytes([n]) for n in arr.shape) + b"t"
    return (b"\x80\x02}" + binstring(key.encode())
            + b"cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85" + binstring(b"b")
            + b"\x87R(K\x01" + shape + dtype + b"\x89" + binstring(arr.astype("<f8").tobytes())
            + b"tbs.")


def test_python2_style_pickle(tmp_path):
    arr = np.arange(12.0).reshape(4, 3) / 7
    path = tmp_path / "py2.pkl"
    path.write_bytes(_py2_array_pickle("v_template", arr))
    with pytest.raises(BodyModelError, match=r"py2\.pkl: missing field\(s\) shapedirs"):
        read_smpl_model(path)
    from fite.body.smpl import read_safe_pickle

    np.testing.assert_array_equal(read_safe_pickle(path)["v_template"], arr)


def test_joints_from_regressor_mean_shape_and_betas(pkl, model_arrays):
    a = model_arrays
    body = load_smpl_body(pkl)
    assert body.joint_names == SMPL_JOINT_NAMES and body.parents.tolist() == list(SMPL_PARENTS)
    assert body.joints.dtype == torch.float64 and body.joints.shape == (24, 3)
    np.testing.assert_allclose(body.vertices.numpy(), a["v_template"], atol=ATOL)
    np.testing.assert_allclose(body.joints.numpy(), a["J_regressor"] @ a["v_template"], atol=ATOL)
    assert torch.equal(body.tpose, torch.zeros(24, 3, dtype=torch.float64))
    info = body.source_info
    assert info == {"model": "smpl", "file": "SMPL_FEMALE.pkl", "gender": "female", "betas": [],
                    "tpose_mesh": False}

    betas = [0.5, -1.0, 2.0]
    shaped = load_smpl_body(pkl, betas=betas)
    v_ref = a["v_template"].copy()
    for i, b in enumerate(betas):  # naive sum of blend shapes
        v_ref += b * a["shapedirs"][:, :, i]
    np.testing.assert_allclose(shaped.vertices.numpy(), v_ref, atol=ATOL)
    np.testing.assert_allclose(shaped.joints.numpy(), a["J_regressor"] @ v_ref, atol=ATOL)
    assert shaped.source_info["betas"] == betas


def test_tpose_mesh_replaces_template(pkl, model_arrays, rng):
    mesh = rng.normal(size=(V, 3))
    body = load_smpl_body(pkl, tpose_vertices=mesh, betas=[0.0] * 10)
    np.testing.assert_array_equal(body.vertices.numpy(), mesh)
    np.testing.assert_allclose(body.joints.numpy(), model_arrays["J_regressor"] @ mesh, atol=ATOL)
    assert body.source_info["tpose_mesh"] is True and body.source_info["betas"] is None
    with pytest.raises(BodyModelError, match="betas must be zero"):
        load_smpl_body(pkl, tpose_vertices=mesh, betas=[1.0])


def test_wrong_vertex_count_and_too_many_betas(pkl, rng):
    with pytest.raises(BodyModelError, match=r"T-pose mesh has shape \(59, 3\); expected \(60, 3\)"):
        load_smpl_body(pkl, tpose_vertices=rng.normal(size=(V - 1, 3)))
    with pytest.raises(BodyModelError, match="got 11 betas; the model has only 10 shape dims"):
        load_smpl_body(pkl, betas=[0.1] * 11)


@pytest.mark.parametrize("J, kind", [(55, "smplx"), (52, "smplh")])
def test_npz_models_and_joint_names(tmp_path, rng, J, kind):
    a = _arrays(rng, J)
    path = tmp_path / f"{kind.upper()}_NEUTRAL.npz"
    np.savez(path, **a)
    model = read_smpl_model(path)
    assert model.kind == kind
    _check_equal(model, a, J)
    body = load_smpl_body(path, betas=[1.0])
    names = body.joint_names
    assert len(names) == J == len(set(names)) and names[:22] == SMPL_JOINT_NAMES[:22]
    assert names[-1] == "right_thumb3" and names[-15] == "right_index1"
    if kind == "smplx":
        assert names[22:25] == ("jaw", "left_eye_smplhf", "right_eye_smplhf")
        assert names[25:28] == ("left_index1", "left_index2", "left_index3")
    else:
        assert names[22] == "left_index1" and names[36] == "left_thumb3"
    assert body.source_info["gender"] == "neutral"
    assert JOINT_NAMES[kind] == names


def test_npz_needing_pickle_is_refused(tmp_path, rng):
    a = _arrays(rng)
    a["weights"] = np.array([a["weights"]], dtype=object)
    path = tmp_path / "m.npz"
    np.savez(path, **a)
    with pytest.raises(BodyModelError, match=r"m\.npz: field 'weights' needs pickle"):
        read_smpl_model(path)


class _Evil:
    def __init__(self, func, arg):
        self.func, self.arg = func, arg

    def __reduce__(self):
        return self.func, (self.arg,)


@pytest.mark.parametrize("kind", ["raw-os", "reduce-os", "eval-py2", "eval-py3"])
def test_other_classes_are_refused_and_never_run(tmp_path, kind):
    marker = tmp_path / "pwned"
    path = tmp_path / "model.pkl"
    if kind == "raw-os":
        path.write_bytes(b"(dp0\nS'x'\ncos\nsystem\n(S'touch %s'\ntRs." % str(marker).encode())
        name = "os.system"
    elif kind == "reduce-os":
        path.write_bytes(pickle.dumps({"v_template": _Evil(os.system, f"touch {marker}")}, 2))
        name = f"{os.system.__module__}.system"
    else:
        code = f"open({str(marker)!r}, 'w').close()"
        protocol = 2 if kind == "eval-py2" else 4  # protocol 2 names Python 2's __builtin__
        path.write_bytes(pickle.dumps({"f": _Evil(eval, code)}, protocol))
        name = "__builtin__.eval" if kind == "eval-py2" else "builtins.eval"
    with pytest.raises(BodyModelError) as e:
        read_smpl_model(path)
    assert str(e.value) == (
        f"{path}: refuses to unpickle class '{name}'; SMPL-family files contain only arrays"
    )
    assert not marker.exists()
    pickle.loads(path.read_bytes())  # the payload is live: a plain unpickler runs it
    assert marker.exists()


def _npz(tmp_path, rng, **changes):
    a = _arrays(rng)
    a.update(changes)
    a = {k: v for k, v in a.items() if v is not None}
    path = tmp_path / "model.npz"
    np.savez(path, **a)
    return path, a


def test_shape_key_and_value_errors(tmp_path, rng):
    cases = [
        ({"weights": np.full((V, 23), 1 / 23)},
         r"model\.npz: field 'weights' has shape \(60, 23\); expected \(V, J\) with V=60, J=24$"),
        ({"J_regressor": None}, r"missing field\(s\) J_regressor"),
        ({"v_template": np.full((V, 3), np.nan)}, "field 'v_template' contains NaN"),
        ({"kintree_table": np.array([[-1] + list(range(1, 24)), list(range(24))])},
         r"'kintree_table' must give joint 0 no parent .* joints \[1, 2,"),
        ({"kintree_table": np.array([[-1] + list(range(29)), list(range(30))])},
         "has 30 joints; expected 24"),
        ({"weights": np.full((V, 24), 1.5 / 24)}, "'weights' rows must sum to 1; row 0 sums to 1.5"),
        ({"f": np.full((F, 3), V)}, r"field 'f' indexes outside \[0, 60\)"),
        ({"shapedirs": np.zeros((V, 2, S))}, r"'shapedirs' has shape \(60, 2, 10\)"),
    ]
    for change, msg in cases:
        path, _ = _npz(tmp_path, rng, **change)
        with pytest.raises(BodyModelError, match=msg):
            read_smpl_model(path)


def test_tiny_weight_deviation_is_renormalised(tmp_path, rng):
    w = rng.random((V, 24))
    w = w / w.sum(1, keepdims=True) * (1 + 1e-5)
    path, _ = _npz(tmp_path, rng, weights=w)
    model = read_smpl_model(path)
    np.testing.assert_allclose(model.weights.sum(1), 1.0, atol=1e-14)


def test_missing_file_and_suffix(tmp_path):
    with pytest.raises(BodyModelError, match="model file not found"):
        read_smpl_model(tmp_path / "nope.pkl")
    (tmp_path / "m.obj").write_text("")
    with pytest.raises(BodyModelError, match="expected .pkl or .npz"):
        read_smpl_model(tmp_path / "m.obj")


@pytest.mark.parametrize("name, gender", [
    ("basicModel_f_lbs_10_207_0_v1.0.0.pkl", "female"), ("SMPL_MALE.pkl", "male"),
    ("SMPLH_female.pkl", "female"), ("smpl.pkl", None),
])
def test_gender_from_file_name(tmp_path, model_arrays, name, gender):
    path = tmp_path / name
    _write_pkl(path, model_arrays)
    assert read_smpl_model(path).gender == gender
