"""Body-model readers on corrupt and hostile input: each loads or raises a FiteError, nothing else.

Seeds are valid files written with fite's writers (``SkinnedBody.save``) or as SMPL releases store
them (``np.savez``; protocol 0/2 pickles of arrays, a scipy csr regressor and stand-in chumpy
objects from throwaway modules); hypothesis mutates their bytes or swaps fields for random arrays.
Size-bound tests check with tracemalloc that a small file claiming a huge size allocates little.
"""

from __future__ import annotations

import contextlib
import functools
import io
import pickle
import re
import struct
import sys
import tempfile
import tracemalloc
import types
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from fuzzing import mutated
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as npst

from fite._util.io import load_npz
from fite.body import SkinnedBody
from fite.body.skinned_body import SMPL_PARENTS
from fite.body.smpl import MAX_CHUMPY_DEPTH, load_smpl_body, read_smpl_model
from fite.errors import BodyModelError, DataError, FiteError
from fite.testing import tiny_body

PEAK_BOUND = 8 << 20  # bytes: parsing overhead of a small file, far below the sizes it claims
HUGE = 10**12  # a count no test file can hold
V, F, S = 20, 12, 4  # a tiny SMPL-layout model (24 joints, as SMPL's kintree requires)
BODY_FIELDS = (
    "vertices",
    "faces",
    "weights",
    "joints",
    "parents",
    "joint_names",
    "tpose",
    "source",
    "format_version",
    "body_hash",
)
SMPL_FIELDS = (
    "v_template",
    "shapedirs",
    "J_regressor",
    "weights",
    "kintree_table",
    "f",
    "posedirs",
)


# ----------------------------------------------------------------------------------------- helpers
@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    """One folder per module: hypothesis reruns a test body many times, rewriting the same files."""
    return tmp_path_factory.mktemp("fuzz")


FIELD_ARRAYS = npst.arrays(
    st.one_of(
        st.just(np.dtype(np.float64)),
        npst.integer_dtypes(),
        npst.boolean_dtypes(),
        npst.complex_number_dtypes(),
        npst.unicode_string_dtypes(max_len=3),
    ),
    st.one_of(
        st.tuples(st.integers(0, V + 1), st.sampled_from([3, 24])),
        npst.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5),
    ),
    elements={"allow_subnormal": False},  # runtime.setup() flushes denormals to zero
)


def _peak(fn: Callable[[], object]) -> tuple[int, BaseException | None]:
    """Peak traced bytes while ``fn`` runs, and the FiteError it raised (None if it returned)."""
    tracemalloc.start()
    try:
        fn()
        error = None
    except FiteError as e:
        error = e
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak, error


def _npz_bytes(arrays: dict, compress: bool = False) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compress else np.savez)(buf, **arrays)
    return buf.getvalue()


@functools.cache
def body_arrays() -> dict[str, np.ndarray]:
    with tempfile.TemporaryDirectory() as d:
        tiny_body().save(Path(d) / "body.npz")
        return load_npz(Path(d) / "body.npz")


@functools.cache
def body_seeds() -> list[bytes]:
    """body.npz as SkinnedBody.save writes it (deflated) and the same arrays stored."""
    return [_npz_bytes(body_arrays(), compress=True), _npz_bytes(body_arrays())]


@functools.cache
def smpl_arrays() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    w = rng.random((V, 24))
    reg = rng.random((24, V)) + 0.1
    return {
        "v_template": rng.normal(size=(V, 3)),
        "shapedirs": rng.normal(size=(V, 3, S)) * 0.01,
        "J_regressor": reg / reg.sum(1, keepdims=True),
        "weights": w / w.sum(1, keepdims=True),
        "kintree_table": np.array([[4294967295, *SMPL_PARENTS[1:]], list(range(24))]),
        "f": rng.integers(0, V, size=(F, 3)).astype(np.uint32),
    }


@contextlib.contextmanager
def _fake_chumpy():
    """Modules ``chumpy.ch`` (``Ch``) and ``chumpy.ch_ops`` (``add``, ``multiply``), only while the
    block runs, so that pickles name chumpy classes as SMPL's do."""
    mods = {n: types.ModuleType(n) for n in ("chumpy", "chumpy.ch", "chumpy.ch_ops")}

    class Ch:
        def __init__(self, x):
            self.x = x

    class add:
        def __init__(self, a, b):
            self.a, self.b = a, b

    class multiply(add):
        pass

    for cls, mod in ((Ch, "chumpy.ch"), (add, "chumpy.ch_ops"), (multiply, "chumpy.ch_ops")):
        cls.__module__, cls.__qualname__ = mod, cls.__name__
        setattr(mods[mod], cls.__name__, cls)
    saved = {n: sys.modules.get(n) for n in mods}
    sys.modules.update(mods)
    try:
        yield types.SimpleNamespace(Ch=Ch, add=add, multiply=multiply)
    finally:
        for n, m in saved.items():
            if m is None:
                sys.modules.pop(n, None)
            else:
                sys.modules[n] = m


@functools.cache
def smpl_seeds() -> list[bytes]:
    return [_npz_bytes(smpl_arrays())]


@functools.cache
def pkl_seeds() -> list[bytes]:
    """Pickles (protocols 0 and 2) with chumpy Ch/add objects and a csr regressor, as SMPL ships."""
    a = dict(smpl_arrays())
    a["J_regressor"] = sp.csr_matrix(a["J_regressor"])
    with _fake_chumpy() as ch:
        a["shapedirs"] = ch.Ch(a["shapedirs"])
        a["v_template"] = ch.add(ch.Ch(a["v_template"] - 1.0), ch.Ch(np.ones((V, 3))))
        return [pickle.dumps(a, protocol=p) for p in (0, 2)]


def _load_smpl(path: Path) -> None:
    body = load_smpl_body(path)
    assert body.num_joints == 24 and body.num_vertices == V


# ----------------------------------------------------------------------------------------- body.npz
def test_seeds_are_valid(tmp_path):
    """The fuzzing below starts from valid files, so it reaches past the first checks."""
    for k, blob in enumerate(body_seeds()):
        (tmp_path / f"{k}.npz").write_bytes(blob)
        assert SkinnedBody.load(tmp_path / f"{k}.npz").hash == tiny_body().hash
    for k, blob in enumerate(smpl_seeds() + pkl_seeds()):
        path = tmp_path / (f"{k}.npz" if k == 0 else f"{k}.pkl")
        path.write_bytes(blob)
        _load_smpl(path)
    np.testing.assert_allclose(
        read_smpl_model(path).v_template, smpl_arrays()["v_template"], atol=1e-12
    )  # the chumpy add was evaluated


@settings(max_examples=200, deadline=None)
@given(blob=mutated(body_seeds))
def test_body_npz_mutations_load_or_raise_fite_error(scratch, blob):
    path = scratch / "body.npz"
    path.write_bytes(blob)
    try:
        body = SkinnedBody.load(path)
    except FiteError as e:
        assert str(path) in str(e) and "\n" not in str(e)
        return
    body.validate()


@settings(max_examples=150, deadline=None)
@given(key=st.sampled_from(BODY_FIELDS), value=st.one_of(st.none(), FIELD_ARRAYS))
def test_body_fields_of_any_dtype_and_shape_load_or_raise_fite_error(scratch, key, value):
    arrays = {k: v for k, v in body_arrays().items() if k != "body_hash"}  # reach the validation
    arrays.pop(key, None)
    if value is not None:
        arrays[key] = value
    path = scratch / "fields.npz"
    path.write_bytes(_npz_bytes(arrays))
    try:
        body = SkinnedBody.load(path)
    except FiteError as e:
        assert str(path) in str(e) and "\n" not in str(e)
        return
    body.validate()
    assert isinstance(body.source_info, dict)


@pytest.mark.parametrize(
    "change, match",
    [
        ({"source": np.array("not json")}, "field 'source' is not a JSON object"),
        ({"source": np.array("[1, 2]")}, "field 'source' is not a JSON object"),
        ({"joint_names": np.arange(6.0)}, "field 'joint_names' has dtype float64; expected text"),
        ({"joint_names": np.array([["a", "b"]] * 3)}, r"field 'joint_names' has shape \(3, 2\)"),
        ({"faces": np.zeros((4, 3))}, "field 'faces' has dtype float64; expected integers"),
        ({"vertices": np.zeros((6, 3), complex)}, "field 'vertices' has dtype complex128"),
        (
            {"format_version": np.array([1, 2])},
            r"field 'format_version' has shape \(2,\); expected \(\)",
        ),
        ({"format_version": np.array("one")}, "field 'format_version' has dtype <U3"),
        (
            {
                "vertices": np.zeros((0, 3)),
                "weights": np.zeros((0, 6)),
                "faces": np.zeros((0, 3), int),
            },
            "the body has 0 vertices and 6 joints; expected at least one of each",
        ),
        (
            {
                "joints": np.zeros((0, 3)),
                "weights": np.zeros((len(body_arrays()["vertices"]), 0)),
                "parents": np.zeros(0, int),
                "tpose": np.zeros((0, 3)),
                "joint_names": np.array([], str),
            },
            "the body has 326 vertices and 0 joints; expected at least one of each",
        ),
    ],
)
def test_body_field_errors_name_file_and_field(tmp_path, change, match):
    arrays = {k: v for k, v in body_arrays().items() if k != "body_hash"}
    arrays.update(change)
    path = tmp_path / "body.npz"
    path.write_bytes(_npz_bytes(arrays))
    with pytest.raises(BodyModelError, match=rf"body\.npz: {match}"):
        SkinnedBody.load(path)


def test_renamed_npy_and_huge_claims_are_data_errors(tmp_path):
    path = tmp_path / "body.npz"
    buf = io.BytesIO()
    np.save(buf, np.zeros((3, 3)))
    path.write_bytes(buf.getvalue())
    with pytest.raises(DataError, match=r"body\.npz: is a single \.npy array"):
        SkinnedBody.load(path)
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f8", "fortran_order": False, "shape": (HUGE, 3)}
    )
    zbuf = io.BytesIO()
    with zipfile.ZipFile(zbuf, "w", zipfile.ZIP_DEFLATED) as zf:
        for k, v in body_arrays().items():
            zf.writestr(f"{k}.npy", header.getvalue() + b"\0" * 24 if k == "vertices" else _npy(v))
    path.write_bytes(zbuf.getvalue())
    SkinnedBody.load(_write(tmp_path / "warm.npz", body_seeds()[0]))  # warm up imports and caches
    peak, error = _peak(lambda: SkinnedBody.load(path))
    assert isinstance(error, DataError) and "field 'vertices' claims shape" in str(error)
    assert peak < PEAK_BOUND


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def _write(path: Path, blob: bytes) -> Path:
    path.write_bytes(blob)
    return path


# ----------------------------------------------------------------------------------------- SMPL
@settings(max_examples=150, deadline=None)
@given(blob=mutated(smpl_seeds))
def test_smpl_npz_mutations_load_or_raise_fite_error(scratch, blob):
    path = scratch / "SMPL_NEUTRAL.npz"
    path.write_bytes(blob)
    try:
        _load_smpl(path)
    except FiteError as e:
        assert str(path) in str(e) and "\n" not in str(e)


@settings(max_examples=150, deadline=None)
@given(key=st.sampled_from(SMPL_FIELDS), value=st.one_of(st.none(), FIELD_ARRAYS))
def test_smpl_fields_of_any_dtype_and_shape_load_or_raise_fite_error(scratch, key, value):
    arrays = dict(smpl_arrays())
    arrays.pop(key, None)
    if value is not None:
        arrays[key] = value
    path = scratch / "SMPL_MALE.npz"
    path.write_bytes(_npz_bytes(arrays))
    try:
        body = load_smpl_body(path)
    except FiteError as e:
        assert str(path) in str(e) and "\n" not in str(e)
        return
    body.validate()


@settings(max_examples=200, deadline=None)
@given(blob=mutated(pkl_seeds))
def test_smpl_pickle_mutations_load_or_raise_fite_error(scratch, blob):
    path = scratch / "SMPL_FEMALE.pkl"
    path.write_bytes(blob)
    try:
        _load_smpl(path)
    except FiteError as e:
        assert str(path) in str(e) and "\n" not in str(e)


class _Reduce:
    """Pickles as ``func(*args)``, so a test can write the calls a hostile file would make."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def _nested_ch(depth: int) -> bytes:
    with _fake_chumpy() as ch:
        obj = ch.Ch(np.zeros((V, 3)))
        for _ in range(depth):
            obj = ch.add(obj, ch.Ch(np.zeros(1)))
        limit = sys.getrecursionlimit()
        sys.setrecursionlimit(max(limit, 20 * depth))
        try:
            return pickle.dumps({**smpl_arrays(), "v_template": obj}, protocol=2)
        finally:
            sys.setrecursionlimit(limit)


def _huge_csr() -> sp.csr_matrix:
    m = sp.csr_matrix(([1.0], ([0], [0])), shape=(1, 3))
    m._shape = (1, 10**9)  # valid indptr for one row; dense it would be 8 GB
    return m


def _string_multiply() -> object:
    with _fake_chumpy() as ch:
        return pickle.dumps({**smpl_arrays(), "v_template": ch.multiply(np.array("ab"), 10**9)}, 2)


@pytest.mark.parametrize(
    "kind, match",
    [
        (
            "binbytes",
            r"not a readable SMPL-family pickle \(UnpicklingError: BINBYTES claims more bytes",
        ),
        (
            "binbytes8",
            r"not a readable SMPL-family pickle \(UnpicklingError: BINBYTES8 claims more",
        ),
        ("reconstruct", r"refuses numpy\._core\.multiarray\._reconstruct of shape \(1000000000,\)"),
        ("sparse", r"field 'J_regressor' is an unreadable sparse matrix \(shape \(1, 1000000000\)"),
        (
            "nested",
            rf"field 'v_template' nests chumpy objects deeper than {MAX_CHUMPY_DEPTH} levels",
        ),
        (
            "string-op",
            r"field 'v_template' is a chumpy chumpy\.ch_ops\.multiply object .* expected numbers",
        ),
    ],
)
def test_smpl_pickles_claiming_huge_sizes_allocate_little(tmp_path, kind, match):
    blobs = {
        "binbytes": lambda: b"\x80\x03B" + struct.pack("<I", 2**31 - 1) + b"abc",
        "binbytes8": lambda: b"\x80\x04\x8e" + struct.pack("<Q", 2**40) + b"abc",
        "reconstruct": lambda: pickle.dumps(
            {"v_template": _Reduce(np._core.multiarray._reconstruct, np.ndarray, (10**9,), b"b")}, 2
        ),
        "sparse": lambda: pickle.dumps({**smpl_arrays(), "J_regressor": _huge_csr()}, 2),
        "nested": lambda: _nested_ch(1200),  # deeper than Python's recursion limit (1000)
        "string-op": _string_multiply,
    }
    path = _write(tmp_path / "SMPL_MALE.pkl", blobs[kind]())
    read_smpl_model(_write(tmp_path / "warm.pkl", pkl_seeds()[1]))  # warm up imports and caches
    peak, error = _peak(lambda: read_smpl_model(path))
    assert isinstance(error, BodyModelError) and error.args[0].startswith(f"{path}: ")
    assert re.search(match, str(error))
    assert peak < PEAK_BOUND


@pytest.mark.parametrize("value", [np.arange(6.0).reshape(2, 3), np.float64(2.5)])
def test_unpickled_dtype_flags_are_checked_before_numpy_trusts_them(tmp_path, value):
    blob = pickle.dumps({"v_template": value}, 2)
    state = b"J\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00t"  # the dtype's (..., -1, -1, flags=0)
    i = blob.index(state)
    flagged = blob[:i] + state.replace(b"K\x00", b"K\x01") + blob[i + len(state) :]
    path = _write(tmp_path / "SMPL_MALE.pkl", flagged)  # flag 1: "holds objects", on float64
    with pytest.raises(BodyModelError, match=r"refuses array dtype dtype\('float64'\)"):
        read_smpl_model(path)


def test_smpl_npz_claiming_a_huge_shape_allocates_little(tmp_path):
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f8", "fortran_order": False, "shape": (HUGE, 3, S)}
    )
    zbuf = io.BytesIO()
    with zipfile.ZipFile(zbuf, "w") as zf:
        for k, v in smpl_arrays().items():
            zf.writestr(f"{k}.npy", header.getvalue() + b"\0" * 8 if k == "shapedirs" else _npy(v))
    path = _write(tmp_path / "SMPL_MALE.npz", zbuf.getvalue())
    read_smpl_model(_write(tmp_path / "warm.npz", smpl_seeds()[0]))
    peak, error = _peak(lambda: read_smpl_model(path))
    assert isinstance(error, BodyModelError) and "field 'shapedirs' claims shape" in str(error)
    assert peak < PEAK_BOUND


def test_smpl_key_and_empty_mesh_errors(tmp_path):
    path = _write(tmp_path / "m.pkl", pickle.dumps({1: np.zeros(3)}, 2))
    with pytest.raises(BodyModelError, match=r"m\.pkl: has a key of type int; expected text keys"):
        read_smpl_model(path)
    empty = {**smpl_arrays(), "v_template": np.zeros((0, 3))}
    path = _write(tmp_path / "m.npz", _npz_bytes(empty))
    with pytest.raises(BodyModelError, match=r"m\.npz: field 'v_template' is empty"):
        read_smpl_model(path)
    path = _write(tmp_path / "m.npz", b"PK\x05\x06" + b"\0" * 18)  # an empty zip
    with pytest.raises(BodyModelError, match=r"m\.npz: missing field\(s\) v_template"):
        read_smpl_model(path)


def test_an_unpickler_message_with_a_newline_stays_one_line(tmp_path):
    from fite.body.smpl import read_safe_pickle
    from fite.errors import BodyModelError

    path = tmp_path / "SMPL_FEMALE.pkl"
    path.write_bytes(b"Pdp0\n.")  # a persistent id, which the restricted unpickler has no loader for
    with pytest.raises(BodyModelError) as e:
        read_safe_pickle(path)
    assert str(path) in str(e.value) and "\n" not in str(e.value) and "persistent" in str(e.value)
