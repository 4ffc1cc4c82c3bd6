"""Data readers on corrupt and hostile input: each loads or raises a FiteError, never anything else.

Seeds are valid files written with fite's own writers (``write_frame``, ``save_npz``, trimesh's
exporters, a tiny ``.mhclo`` + ``.obj``); hypothesis mutates their bytes or tokens. Size-bound tests
check with tracemalloc that a small file claiming a huge count allocates little.
"""

from __future__ import annotations

import functools
import io
import json
import re
import struct
import tracemalloc
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import trimesh
from fuzzing import mutated
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as npst

from fite._util.io import load_npz, save_npz
from fite.data import NEEDS, ScanFrame, Subject, frame_from_arrays, read_frame, write_frame
from fite.data.frame import ALL_FIELDS
from fite.data.importers.scans import read_mesh, read_pose_file
from fite.errors import DataError, FiteError, NonFiniteError, ShapeError
from fite.synth.mhclo import read_mhclo, read_obj_polygons

MAKEHUMAN = Path(__file__).resolve().parents[3] / "shared" / "data" / "makehuman" / "clothes"
PEAK_BOUND = 8 << 20  # bytes: parsing overhead of a small file, far below the sizes it claims
HUGE = 10**12  # a count no test file can hold
J = 6  # joints of the frames here (fite.testing.tiny_body's count)


# ----------------------------------------------------------------------------------------- helpers
@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    """One folder per module: hypothesis reruns a test body many times, rewriting the same files."""
    return tmp_path_factory.mktemp("fuzz")


TOKENS = (
    "nan",
    "inf",
    "-inf",
    "-1",
    "0",
    "1e308",
    "99999999999999999999",
    "-",
    "x",
    "",
    "1e-400",
    "٣",
    "2147483648",
    "0.5",
    "verts",
    "delete_verts",
    "f",
    "v",
    "3 - 1",
)


@st.composite
def mutated_text(draw, seeds: Callable[[], list[bytes]]) -> bytes:
    """A text seed with tokens replaced by troublesome ones, lines deleted or duplicated."""
    lines = draw(st.sampled_from(seeds())).decode().split("\n")
    for _ in range(draw(st.integers(1, 4))):
        k = draw(st.integers(0, len(lines) - 1))
        kind = draw(st.sampled_from(("token", "token", "delete", "duplicate")))
        if kind == "token":
            parts = re.split(r"(\s+)", lines[k])
            j = draw(st.integers(0, len(parts) - 1))
            parts[j] = draw(st.sampled_from(TOKENS))
            lines[k] = "".join(parts)
        elif kind == "delete" and len(lines) > 1:
            del lines[k]
        else:
            lines.insert(k, lines[k])
    return "\n".join(lines).encode()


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


def _zip(members: dict[str, bytes], compression: int = zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def _npy_claiming(shape: tuple[int, ...], payload: bytes = b"\0" * 16) -> bytes:
    """An .npy member whose header claims ``shape`` float64 but which holds only ``payload``."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    return buf.getvalue() + payload


def _frame(num_points: int = 5, joints: int = J) -> ScanFrame:
    rng = np.random.default_rng(0)
    tet = trimesh.creation.icosphere(subdivisions=0)
    n = rng.normal(size=(num_points, 3))
    return ScanFrame(
        pose=rng.normal(size=(joints, 3)) * 0.1,
        transl=np.ones(3),
        scan_v=np.asarray(tet.vertices),
        scan_f=np.asarray(tet.faces),
        scan_pc=rng.normal(size=(num_points, 3)).astype(np.float32),
        scan_n=(n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32),
    )


@functools.cache
def frame_seeds() -> list[bytes]:
    """A frame written by write_frame (deflated) and the same arrays stored uncompressed."""
    fr = _frame()
    arrays = {k: getattr(fr, k) for k in ALL_FIELDS}
    stored = io.BytesIO()
    np.savez(stored, **arrays)
    deflated = io.BytesIO()
    np.savez_compressed(deflated, **arrays)
    return [stored.getvalue(), deflated.getvalue()]


def _check_frame(fr: ScanFrame, num_joints: int | None) -> None:
    """What a successfully read frame guarantees."""
    assert fr.pose.ndim == 2 and fr.pose.shape[1] == 3 and np.isfinite(fr.pose).all()
    assert num_joints is None or len(fr.pose) == num_joints
    assert fr.transl.shape == (3,) and np.isfinite(fr.transl).all()
    for key in ("scan_v", "scan_pc", "scan_n"):
        a = getattr(fr, key)
        assert a is None or (a.ndim == 2 and a.shape[1] == 3 and len(a) and np.isfinite(a).all())
    if fr.has_mesh:
        assert fr.scan_f.dtype == np.int64 and 0 <= fr.scan_f.min() <= fr.scan_f.max() < len(
            fr.scan_v
        )
    if fr.has_points:
        assert fr.scan_pc.shape == fr.scan_n.shape


# ----------------------------------------------------------------------------------------- frames
@settings(max_examples=200, deadline=None)
@given(blob=mutated(frame_seeds), num_joints=st.sampled_from([None, J]))
def test_read_frame_mutations_load_or_raise_fite_error(scratch, blob, num_joints):
    path = scratch / "frame.npz"
    path.write_bytes(blob)
    try:
        fr = read_frame(path, needs=NEEDS["pose"], num_joints=num_joints)
    except FiteError as e:
        assert str(path) in str(e) and "\n" not in str(e)
        return
    _check_frame(fr, num_joints)


@settings(max_examples=100, deadline=None)
@given(
    blob=st.one_of(
        st.binary(max_size=200),
        st.binary(max_size=200).map(lambda b: b"PK\x03\x04" + b),
        st.binary(max_size=200).map(lambda b: b"\x93NUMPY" + b),
    )
)
def test_read_frame_random_bytes_raise_fite_error(scratch, blob):
    path = scratch / "random.npz"
    path.write_bytes(blob)
    with pytest.raises(FiteError, match=re.escape(str(path))):
        read_frame(path)


DTYPES = st.one_of(
    npst.floating_dtypes(),
    npst.integer_dtypes(),
    npst.unsigned_integer_dtypes(),
    npst.boolean_dtypes(),
    npst.complex_number_dtypes(),
    npst.unicode_string_dtypes(max_len=3),
    npst.datetime64_dtypes(),
)
FLOATS = st.floats(allow_subnormal=False)  # runtime.setup() flushes denormals to zero
SHAPES = st.one_of(
    st.tuples(st.integers(0, 7), st.sampled_from([3, 3, 3, 2])),
    npst.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=7),
)


@st.composite
def field_values(draw) -> dict:
    """Frame fields of random dtypes and shapes (often the right ones), some as ragged lists."""
    fields = {}
    for key in ALL_FIELDS:
        if key in ("pose", "transl") and draw(st.integers(0, 19)) or draw(st.booleans()):
            if draw(st.integers(0, 9)) == 0:
                fields[key] = draw(st.lists(st.lists(FLOATS, max_size=3), max_size=3))
                continue
            dtype = np.dtype(np.float64) if draw(st.booleans()) else draw(DTYPES)
            shape = {"pose": (J, 3), "transl": (3,)}.get(key) if draw(st.booleans()) else None
            fields[key] = draw(
                npst.arrays(
                    dtype,
                    shape or draw(SHAPES),
                    elements=({"allow_subnormal": False} if dtype.kind in "fc" else None),
                )
            )
    return fields


@settings(max_examples=150, deadline=None)
@given(fields=field_values(), num_joints=st.sampled_from([None, J]))
def test_frame_from_arrays_builds_valid_frames_or_raises_fite_error(fields, num_joints):
    try:
        fr = frame_from_arrays(fields, where="f.npz", num_joints=num_joints)
    except FiteError as e:
        assert str(e).startswith("f.npz: ") and "\n" not in str(e)
        return
    _check_frame(fr, num_joints)


def test_known_npz_failures_are_data_errors(tmp_path):
    fr = _frame()
    good = tmp_path / "good.npz"
    write_frame(good, fr)
    npy = tmp_path / "renamed.npz"
    npy.write_bytes(_npy(np.zeros((4, 3))))  # np.load returns an ndarray, not a context manager
    with pytest.raises(DataError, match=r"renamed\.npz: is a single \.npy array"):
        read_frame(npy)
    blob = bytearray(good.read_bytes())
    h = zipfile.ZipFile(good).getinfo("scan_pc.npy").header_offset
    start = h + 30 + sum(struct.unpack("<HH", blob[h + 26 : h + 30]))  # after the local header
    blob[start + 8 : start + 24] = b"\xff" * 16  # corrupt the deflate stream: zlib.error
    bad = tmp_path / "zlib.npz"
    bad.write_bytes(bytes(blob))
    with pytest.raises(DataError, match=r"zlib\.npz: not a readable npz file \((error|BadZipFile)"):
        read_frame(bad)
    obj = tmp_path / "object.npz"
    np.savez(
        obj, pose=np.zeros((J, 3)), transl=np.zeros(3), scan_pc=np.array([None, 1], dtype=object)
    )
    with pytest.raises(DataError, match=r"object\.npz: field 'scan_pc' needs pickle"):
        read_frame(obj)
    bz = tmp_path / "bzip2.npz"
    bz.write_bytes(
        _zip(
            {"pose.npy": _npy(np.zeros((J, 3))), "transl.npy": _npy(np.zeros(3))}, zipfile.ZIP_BZIP2
        )
    )
    with pytest.raises(DataError, match="compression method 12"):
        read_frame(bz)
    text = tmp_path / "header.npz"
    for bad, error in ((b"'shape': (3,,) }", "ValueError"), (b"'shape': ((3,), ", "TokenError")):
        header = _npy(np.zeros(3)).replace(b"'shape': (3,), }", bad)  # same length: same layout
        text.write_bytes(_zip({"pose.npy": _npy(np.zeros((J, 3))), "transl.npy": header}))
        with pytest.raises(DataError, match=rf"header\.npz: not a readable npz file \({error}"):
            read_frame(text)


@pytest.mark.parametrize(
    "change, error, match",
    [
        (
            {"scan_pc": np.full((5, 3), np.nan, np.float32)},
            NonFiniteError,
            "field 'scan_pc' contains NaN",
        ),
        (
            {"scan_n": np.zeros((4, 3), np.float32)},
            ShapeError,
            r"field 'scan_n' has shape \(4, 3\)",
        ),
        (
            {"scan_f": np.zeros((2, 3))},
            ShapeError,
            "field 'scan_f' has dtype float64; expected int",
        ),
        ({"scan_f": np.full((2, 3), 99)}, DataError, r"field 'scan_f' indexes outside \[0, 12\)"),
        ({"scan_v": np.zeros((0, 3))}, DataError, "field 'scan_v' is empty"),
        ({"pose": np.array(["a"] * 18)}, ShapeError, "field 'pose' has dtype <U1; expected float"),
        ({"pose": np.zeros((J, 3), complex)}, ShapeError, "field 'pose' has dtype complex128"),
        (
            {"transl": np.array([0, np.inf, 0])},
            NonFiniteError,
            "field 'transl' contains NaN or Inf",
        ),
        (
            {"scan_pc": np.zeros((5, 2), np.float32)},
            ShapeError,
            r"field 'scan_pc' has shape \(5, 2\)",
        ),
    ],
)
def test_frame_field_errors_name_file_and_field(tmp_path, change, error, match):
    fr = _frame()
    arrays = {**{k: getattr(fr, k) for k in ALL_FIELDS}, **change}
    path = tmp_path / "0001.npz"
    np.savez(path, **arrays)
    with pytest.raises(error, match=rf"0001\.npz: {match}"):
        read_frame(path)


def test_wrong_joint_count_is_caught_where_frames_meet_the_body(tmp_path, tiny):
    from fite.avatar.train import load_frames
    from fite.testing import avatar_config as tiny_cfg

    root = tmp_path / "s"
    tiny.save(root / "body.npz")
    write_frame(root / "train" / "0000.npz", _frame(num_points=40))
    write_frame(root / "train" / "0001.npz", _frame(num_points=25))  # another point count: fine
    subject = Subject(root)
    assert subject.num_joints == J == tiny.num_joints
    frames = load_frames(subject, 0, tiny_cfg())
    assert [len(f.points) for f in frames] == [40, 25]  # the losses take each frame's points apart
    write_frame(root / "train" / "0002.npz", _frame(joints=24))
    match = r"train/0002\.npz: field 'pose' has 24 joints; expected 6 \(the body's joint count\)"
    with pytest.raises(ShapeError, match=match):
        subject.read("train", 2)
    with pytest.raises(ShapeError, match=match):
        list(subject.iter_frames("train"))
    with pytest.raises(ShapeError, match=match):
        load_frames(subject, 0, tiny_cfg())
    assert Subject(tmp_path).num_joints is None  # no body.npz: nothing to check against


def _deflated_member_claiming(size: int) -> bytes:
    """A valid frame whose 'transl' member's zip headers claim ``size`` uncompressed bytes."""
    blob = bytearray(
        _zip(
            {"pose.npy": _npy(np.zeros((J, 3))), "transl.npy": _npy(np.zeros(3))},
            zipfile.ZIP_DEFLATED,
        )
    )
    for sig, off in ((b"PK\x03\x04", 22), (b"PK\x01\x02", 24)):
        pos = [m.start() for m in re.finditer(re.escape(sig), bytes(blob))][1]  # second member
        blob[pos + off : pos + off + 4] = struct.pack("<I", size)
    return bytes(blob)


@pytest.mark.parametrize("kind", ["npy-header-stored", "npy-header-deflated", "zip-header"])
def test_npz_claiming_a_huge_size_allocates_little(tmp_path, kind):
    path = tmp_path / "huge.npz"
    pose = _npy(np.zeros((J, 3)))
    if kind == "zip-header":
        path.write_bytes(_deflated_member_claiming(2**32 - 2))
    else:
        compression = zipfile.ZIP_STORED if kind.endswith("stored") else zipfile.ZIP_DEFLATED
        path.write_bytes(
            _zip(
                {
                    "pose.npy": pose,
                    "transl.npy": _npy(np.zeros(3)),
                    "scan_pc.npy": _npy_claiming((HUGE, 3)),
                },
                compression,
            )
        )
    save_npz(tmp_path / "warm.npz", {"pose": np.zeros((J, 3)), "transl": np.zeros(3)})
    load_npz(tmp_path / "warm.npz")  # imports and caches warmed up before tracing
    peak, error = _peak(lambda: read_frame(path))
    assert isinstance(error, DataError) and "huge.npz" in str(error)
    assert ("cannot hold" if kind == "zip-header" else "claims shape") in str(error)
    assert peak < PEAK_BOUND


# ------------------------------------------------------------------------------------- MakeHuman
MHCLO = """# a tiny garment
name tiny
obj_file tiny.obj
x_scale 1 2 1.5
y_scale 0 3 2.0
z_scale 2 3 0.5
verts 0
0 1 2 0.2 0.3 0.5 0.01 -0.02 0.03
3
1 2 3 0.10000 0.45000 0.45001 0 0 0
2 3 0 1 0 0 0 0 0

delete_verts
0 - 3 7
9 - 12
"""
OBJ = "# tiny\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nvt 0 0\nf 1/1 2/1 3/1\nf 1 3 4\nf -4 -3 -1 -2\n"


@functools.cache
def mhclo_seeds() -> list[bytes]:
    return [MHCLO.encode()]


@functools.cache
def obj_seeds() -> list[bytes]:
    return [OBJ.encode()]


def _check_binding(b) -> None:
    G = b.num_vertices
    assert b.refs.shape == b.bary.shape == b.offsets.shape == (G, 3) and b.refs.dtype == np.int64
    assert np.isfinite(b.bary).all() and np.isfinite(b.offsets).all() and b.refs.min() >= 0
    assert np.allclose(b.bary.sum(1), 1, atol=1e-3) and b.delete_verts.dtype == np.int64


def test_seeds_are_valid(tmp_path):
    """The fuzzing below starts from valid files, so it reaches past the first checks."""
    for k, blob in enumerate(frame_seeds()):
        (tmp_path / f"{k}.npz").write_bytes(blob)
        _check_frame(read_frame(tmp_path / f"{k}.npz", needs=ALL_FIELDS, num_joints=J), J)
    (tmp_path / "tiny.mhclo").write_text(MHCLO)
    b = read_mhclo(tmp_path / "tiny.mhclo")
    _check_binding(b)
    assert b.num_vertices == 4 and b.delete_verts.tolist() == [0, 1, 2, 3, 7, 9, 10, 11, 12]
    (tmp_path / "tiny.obj").write_text(OBJ)
    v, f = read_obj_polygons(tmp_path / "tiny.obj")
    assert v.shape == (4, 3) and f.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 3], [0, 3, 2]]
    for suffix, blobs in mesh_seeds().items():
        for k, blob in enumerate(blobs):
            (tmp_path / f"{k}{suffix}").write_bytes(blob)
            v, f = read_mesh(tmp_path / f"{k}{suffix}")
            assert v.shape == (8, 3) and f.shape == (12, 3)


@settings(max_examples=150, deadline=None)
@given(text=st.one_of(mutated_text(mhclo_seeds), mutated(mhclo_seeds)))
def test_mhclo_mutations_load_or_raise_data_error(scratch, text):
    path = scratch / "tiny.mhclo"
    path.write_bytes(text)
    try:
        b = read_mhclo(path)
    except FiteError as e:
        assert str(e).startswith(str(path)) and "\n" not in str(e)
        return
    _check_binding(b)


@settings(max_examples=150, deadline=None)
@given(text=st.one_of(mutated_text(obj_seeds), mutated(obj_seeds)))
def test_obj_mutations_load_or_raise_data_error(scratch, text):
    path = scratch / "tiny.obj"
    path.write_bytes(text)
    try:
        v, f = read_obj_polygons(path)
    except FiteError as e:
        assert str(e).startswith(str(path)) and "\n" not in str(e)
        return
    assert v.shape[1] == 3 and np.isfinite(v).all() and f.shape[1] == 3 and f.dtype == np.int64
    assert len(f) == 0 or 0 <= f.min() <= f.max() < len(v)


def _makehuman_files() -> list[Path]:
    if not MAKEHUMAN.is_dir():
        pytest.skip(f"MakeHuman samples {MAKEHUMAN} are absent")
    return sorted(MAKEHUMAN.glob("*/*.mhclo"))


@functools.cache
def makehuman_seeds() -> list[bytes]:
    return [p.read_bytes() for p in sorted(MAKEHUMAN.glob("*/*.mhclo"))[:2]]


def test_makehuman_mutations_load_or_raise_data_error(scratch):
    _makehuman_files()  # skips without the samples; mutated copies go to the scratch folder only

    @settings(max_examples=25, deadline=None)
    @given(text=mutated_text(makehuman_seeds))
    def check(text):
        path = scratch / "mh.mhclo"
        path.write_bytes(text)
        try:
            _check_binding(read_mhclo(path))
        except FiteError as e:
            assert str(e).startswith(str(path)) and "\n" not in str(e)

    check()


@pytest.mark.parametrize(
    "line, match",
    [
        (
            "1 2 3 0.5 0.5 0.5 0 0 0",
            r"weights \[0\.5, 0\.5, 0\.5\] sum to 1\.5; expected barycentric",
        ),
        ("1 2 3 0 0 0 0 0 0", "sum to 0; expected barycentric"),
        ("1 2 3 nan 0.5 0.5 0 0 0", "NaN or Inf weight or offset"),
        ("1 2 3 1 0 0 inf 0 0", "NaN or Inf weight or offset"),
        ("1 2 999999999 1 0 0 0 0 0", r"references base vertices \[1, 2, 999999999\]"),
        ("99999999999999999999", "index beyond 2147483647"),
    ],
)
def test_bad_vertex_lines_name_the_line(tmp_path, line, match):
    path = tmp_path / "g.mhclo"
    path.write_text(MHCLO.replace("3\n1 2 3 0.10000", f"{line}\n1 2 3 0.10000"))
    with pytest.raises(DataError, match=rf"g\.mhclo:9: .*{match}"):
        read_mhclo(path)


def test_makehuman_samples_still_read():
    for path in _makehuman_files():
        b = read_mhclo(path)
        _check_binding(b)
        v, f = read_obj_polygons(b.obj_path)
        assert len(v) == b.num_vertices and len(b.delete_verts) > 100


@pytest.mark.parametrize(
    "text, match",
    [
        (
            MHCLO.replace("9 - 12", "0 - 999999999"),
            r"g\.mhclo:15: delete_verts 999999999 is outside",
        ),
        (MHCLO.replace("9 - 12", f"0 - {HUGE}"), r"g\.mhclo:15: delete_verts has an index beyond"),
        (MHCLO.replace("9 - 12", "0 - 131071\n" * 50), None),  # large but legitimate: one mask
        (MHCLO.replace("verts 0\n", f"verts 0\n{HUGE**2}\n"), r"g\.mhclo:8: .* index beyond"),
    ],
)
def test_mhclo_claiming_huge_counts_allocates_little(tmp_path, text, match):
    path = tmp_path / "g.mhclo"
    path.write_text(text)
    (tmp_path / "warm.mhclo").write_text(MHCLO)
    read_mhclo(tmp_path / "warm.mhclo")  # warm up
    peak, error = _peak(lambda: read_mhclo(path))
    if match is None:
        assert error is None
    else:
        assert isinstance(error, DataError) and re.search(match, str(error))
    assert peak < PEAK_BOUND


def test_obj_errors_name_the_line_and_bound_indices(tmp_path):
    path = tmp_path / "g.obj"
    path.write_text(OBJ.replace("v 1 0 0", "v 1 nan 0"))
    with pytest.raises(DataError, match=r"g\.obj:3: 'v' line has a NaN or Inf"):
        read_obj_polygons(path)
    path.write_text(OBJ + f"f 1 2 {HUGE}\n")
    peak, error = _peak(lambda: read_obj_polygons(path))
    assert isinstance(error, DataError) and "g.obj:10: 'f' line has an index beyond" in str(error)
    assert peak < PEAK_BOUND
    path.write_text(OBJ + "f 1 2 9\n")
    with pytest.raises(DataError, match=r"g\.obj: face indices outside the 4 vertices"):
        read_obj_polygons(path)


# ----------------------------------------------------------------------------------------- scans
@functools.cache
def mesh_seeds() -> dict[str, list[bytes]]:
    box = trimesh.creation.box()
    return {
        ".ply": [box.export(file_type="ply"), box.export(file_type="ply", encoding="ascii")],
        ".obj": [box.export(file_type="obj").encode()],
    }


@settings(max_examples=150, deadline=None)
@given(suffix=st.sampled_from([".ply", ".obj"]), data=st.data())
def test_scan_mesh_mutations_load_or_raise_data_error(scratch, suffix, data):
    seeds = functools.partial(lambda s: mesh_seeds()[s], suffix)
    blob = data.draw(
        mutated(seeds) if suffix == ".ply" else st.one_of(mutated(seeds), mutated_text(seeds))
    )
    path = scratch / f"scan{suffix}"
    path.write_bytes(blob)
    try:
        v, f = read_mesh(path)
    except FiteError as e:
        assert str(e).startswith(str(path)) and "\n" not in str(e)
        return
    assert v.shape[1] == 3 and np.isfinite(v).all() and f.shape[1] == 3 and len(f)
    assert 0 <= f.min() <= f.max() < len(v)


@pytest.mark.parametrize("encoding", ["binary_little_endian", "ascii"])
def test_ply_claiming_a_huge_count_allocates_little(tmp_path, encoding):
    path = tmp_path / "huge.ply"
    header = (
        f"ply\nformat {encoding} 1.0\nelement vertex {HUGE}\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    )
    if encoding == "ascii":
        data = b"0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    else:
        data = np.eye(3, dtype="<f4").tobytes() + b"\x03" + np.arange(3, dtype="<i4").tobytes()
    path.write_bytes(header.encode() + data)
    good = tmp_path / "good.ply"
    good.write_bytes(mesh_seeds()[".ply"][0])
    read_mesh(good)  # warm up trimesh's PLY reader
    peak, error = _peak(lambda: read_mesh(path))
    assert error is None or isinstance(error, DataError)
    assert peak < PEAK_BOUND


def test_scan_faces_outside_the_vertices_are_refused(tmp_path):
    ply = tmp_path / "bad.ply"  # trimesh passes PLY faces through unchecked (process=False)
    ply.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 2\nproperty list uchar int vertex_indices\n"
        "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n3 0 1 7\n"
    )
    with pytest.raises(
        DataError, match=r"bad\.ply: faces index outside the 3 vertices \(min 0, max 7\)"
    ):
        read_mesh(ply)
    obj = tmp_path / "bad.obj"  # trimesh's OBJ reader raises IndexError: wrapped
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 7\n")
    with pytest.raises(DataError, match=r"bad\.obj: not a readable triangle mesh \(IndexError"):
        read_mesh(obj)


def test_deeply_nested_pose_json_is_a_data_error(tmp_path):
    path = tmp_path / "pose.json"
    path.write_text("[" * 100_000)
    with pytest.raises(DataError, match=r"pose\.json: not valid JSON \(RecursionError"):
        read_pose_file(path, J)
    path.write_text(json.dumps({"pose": [[10**400] * 3] * J, "transl": [0, 0, 0]}))
    with pytest.raises(DataError, match=r"pose\.json: pose/transl are not numeric arrays"):
        read_pose_file(path, J)


@settings(max_examples=100, deadline=None)
@given(
    text=mutated_text(
        lambda: [
            json.dumps({"pose": np.zeros((J, 3)).tolist(), "transl": [0.0, 1.0, 2.0]}).encode()
        ]
    )
)
def test_pose_json_mutations_load_or_raise_data_error(scratch, text):
    path = scratch / "pose.json"
    path.write_bytes(text)
    try:
        pose, transl = read_pose_file(path, J)
    except FiteError as e:
        assert str(e).startswith(str(path))
        return
    assert pose.shape == (J, 3) and transl.shape == (3,)
    assert np.isfinite(pose).all() and np.isfinite(transl).all()
