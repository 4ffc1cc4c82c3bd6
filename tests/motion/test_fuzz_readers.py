"""Hostile input to the motion readers: read_bvh, retarget_bvh and MotionSequence.load.

Whatever arrives, a reader either succeeds or raises a FiteError; any other exception (ValueError,
MemoryError, LinAlgError, ZeroDivisionError, ...) fails these tests. The properties mutate a small
valid BVH built here (and the CMU files when the shared data is present), random bytes, and motion
npz files; the unit tests pin each known bad case to its error class and message.
"""

from __future__ import annotations

import io
import logging
import re
import time
import tracemalloc
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from fite.errors import DataError, FiteError, NonFiniteError
from fite.motion.bvh import read_bvh
from fite.motion.retarget import resample_sequence, retarget_bvh
from fite.motion.sequence import MotionSequence

# NaN on its way to scipy shows first as a numpy RuntimeWarning: fail on it too.
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")
FUZZ = dict(
    deadline=None,
    derandomize=True,  # the same examples every run
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
MAX_PEAK_BYTES = 50 * 2**20  # tracemalloc peak while refusing a file that claims 10^12 of something
MAX_REFUSE_S = 1.0  # wall time to refuse such a file on a slow 2-core machine
CMU_FRAMES = 6  # frames kept from each CMU file for mutation: real hierarchy, quick to retarget

# A MotionBuilder-named skeleton (CMU layout, file units): (name, parent, OFFSET).
SKELETON = [
    ("Hips", None, (0, 0, 0)),
    ("LeftUpLeg", "Hips", (1.5, -0.5, 0)),
    ("LeftLeg", "LeftUpLeg", (0, -7, 0)),
    ("LeftFoot", "LeftLeg", (0, -7, 0)),
    ("LeftToeBase", "LeftFoot", (0, -0.5, 2)),
    ("RightUpLeg", "Hips", (-1.5, -0.5, 0)),
    ("RightLeg", "RightUpLeg", (0, -7, 0)),
    ("RightFoot", "RightLeg", (0, -7, 0)),
    ("RightToeBase", "RightFoot", (0, -0.5, 2)),
    ("LowerBack", "Hips", (0, 1, 0)),
    ("Spine", "LowerBack", (0, 2, 0)),
    ("Spine1", "Spine", (0, 2, 0)),
    ("Neck", "Spine1", (0, 1.5, 0)),
    ("Neck1", "Neck", (0, 1, 0)),
    ("Head", "Neck1", (0, 1, 0)),
    ("LeftShoulder", "Spine1", (1, 1, 0)),
    ("LeftArm", "LeftShoulder", (2, 0, 0)),
    ("LeftForeArm", "LeftArm", (4, 0, 0)),
    ("LeftHand", "LeftForeArm", (4, 0, 0)),
    ("LeftFingerBase", "LeftHand", (1, 0, 0)),
    ("RightShoulder", "Spine1", (-1, 1, 0)),
    ("RightArm", "RightShoulder", (-2, 0, 0)),
    ("RightForeArm", "RightArm", (-4, 0, 0)),
    ("RightHand", "RightForeArm", (-4, 0, 0)),
    ("RightFingerBase", "RightHand", (-1, 0, 0)),
]
NUM_FRAMES = 4
ROOT_CHANNELS = "Xposition Yposition Zposition Zrotation Yrotation Xrotation"
JOINT_CHANNELS = "Zrotation Xrotation Yrotation"


def bvh_text(
    skeleton=SKELETON,
    offsets: dict | None = None,
    frames: int = NUM_FRAMES,
    frame_time: str = "0.0333333",
) -> str:
    """A valid BVH file: root with 6 channels, joints with 3, an End Site on each leaf."""
    offsets = offsets or {}
    kids: dict[str | None, list] = {}
    for name, parent, off in skeleton:
        kids.setdefault(parent, []).append((name, offsets.get(name, off)))
    out: list[str] = ["HIERARCHY"]

    def joint(name, off, depth):
        pad = "  " * depth
        out.append(f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {name}")
        out.append(f"{pad}{{")
        out.append(f"{pad}  OFFSET {' '.join(f'{v:g}' for v in off)}")
        out.append(
            f"{pad}  CHANNELS {6 if depth == 0 else 3} {ROOT_CHANNELS if depth == 0 else JOINT_CHANNELS}"
        )
        for child, child_off in kids.get(name, []):
            joint(child, child_off, depth + 1)
        if name not in kids:
            out.extend([f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET 0 1 0", f"{pad}  }}"])
        out.append(f"{pad}}}")

    joint(*kids[None][0], 0)
    C = 6 + 3 * (len(skeleton) - 1)
    rng = np.random.default_rng(0)
    values = rng.uniform(-30, 30, (frames, C)).round(4)
    values[:, 1] += 16  # the root above the floor
    out += ["MOTION", f"Frames: {frames}", f"Frame Time: {frame_time}"]
    out += [" ".join(f"{v:.4f}" for v in row) for row in values]
    return "\n".join(out) + "\n"


def _cmu_text(path: Path) -> str:
    """A CMU file cut to its first CMU_FRAMES frames."""
    head, motion = path.read_text().split("MOTION", 1)
    lines = motion.strip("\n").splitlines()
    return (
        head
        + "MOTION\n"
        + f"Frames: {CMU_FRAMES}\n"
        + lines[1]
        + "\n"
        + "\n".join(lines[2 : 2 + CMU_FRAMES])
        + "\n"
    )


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def _write(folder: Path, data: str | bytes, name: str = "m.bvh") -> Path:
    path = folder / name
    if isinstance(data, bytes):
        path.write_bytes(data)
    else:
        path.write_text(data, encoding="utf-8")
    return path


def _read_and_retarget(path: Path, body) -> None:
    """read_bvh, then retarget_bvh at 30 fps as ``fite motion`` does; only FiteError may escape."""
    try:
        bvh = read_bvh(path)
    except FiteError:
        return
    try:
        seq = retarget_bvh(bvh, body, fps=30.0)
    except FiteError:
        return
    seq.validate()  # finite poses and transl of the body's shape


# --- Property (a): random bytes and text -----------------------------------------------------


@settings(max_examples=300, **FUZZ)
@given(
    data=st.one_of(
        st.binary(max_size=600),
        st.text(max_size=600).map(str.encode),
        st.text(max_size=400).map(lambda t: ("HIERARCHY\nROOT Hips\n{\n" + t).encode()),
    )
)
def test_random_bytes(fuzz_dir, smpl_like, data):
    _read_and_retarget(_write(fuzz_dir, data), smpl_like)


# --- Property (b): mutations of a valid BVH --------------------------------------------------

NASTY = [
    "0",
    "-0",
    "0.0",
    "1e999",
    "-1e999",
    "nan",
    "NaN",
    "inf",
    "-inf",
    "Infinity",
    "1e12",
    "1000000000000",
    "99999999999999999999999",
    "1e-320",
    "-1",
    "٣",
    "²",
    "１",
    "1_0",
    "0x10",
    "{",
    "}",
    "ROOT",
    "JOINT",
    "End",
    "Site",
    "OFFSET",
    "CHANNELS",
    "MOTION",
    "Frames:",
    "Frame",
    "Time:",
    "Xrotation",
    "Yposition",
    "Wrotation",
    "6",
    "7",
    "3",
    "",
    "-",
    "e",
    ".",
    "1e",
    "+",
]
NUMBER = st.one_of(
    st.sampled_from(
        [
            "0",
            "-0",
            "1e999",
            "nan",
            "inf",
            "1e12",
            "1000000000000",
            "1e-320",
            "٣",
            "²",
            "1_0",
            "-1",
            "0.5",
        ]
    ),
    st.floats(allow_subnormal=False).map(repr),  # fite.runtime flushes denormals
    st.integers(-(10**30), 10**30).map(str),
)
TOKEN = st.one_of(st.sampled_from(NASTY), st.text(max_size=4), NUMBER)


# Number edits weigh most: they often leave a file that parses, so retargeting gets hostile values too.
OPS = ["number"] * 4 + ["token", "delete", "duplicate", "swap", "truncate", "insert"]


@st.composite
def mutations(draw, text: str) -> str:
    """``text`` with 1 to 3 edits: token replaced, line deleted, duplicated or swapped, truncation."""
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, 3))):
        if not lines:
            break
        tail = max(
            0, len(lines) - NUM_FRAMES - 4
        )  # half the edits hit MOTION, its header, the frames
        i = draw(st.integers(0, len(lines) - 1) | st.integers(tail, len(lines) - 1))
        op = draw(st.sampled_from(OPS))
        if op in ("token", "number"):
            toks = lines[i].split()
            if op == "number":  # a number for a number: the file often still parses, and retargets
                nums = [k for k, t in enumerate(toks) if re.fullmatch(r"[-+.0-9e]+", t)]
                toks_at = draw(st.sampled_from(nums)) if nums else None
            else:
                toks_at = draw(st.integers(0, len(toks) - 1)) if toks else None
            if toks_at is not None:
                toks[toks_at] = draw(NUMBER if op == "number" else TOKEN)
                lines[i] = " ".join(toks)
        elif op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "swap":
            k = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[k] = lines[k], lines[i]
        elif op == "truncate":
            lines = lines[:i] + [lines[i][: draw(st.integers(0, len(lines[i])))]]
        else:
            lines.insert(i, " ".join(draw(st.lists(TOKEN, max_size=4))))
    return "\n".join(lines) + "\n"


@settings(max_examples=250, **FUZZ)
@given(text=mutations(bvh_text()))
def test_mutated_bvh(fuzz_dir, smpl_like, text):
    _read_and_retarget(_write(fuzz_dir, text), smpl_like)


@pytest.mark.parametrize("name", ["cmu_01_01", "cmu_131_01"])
def test_mutated_cmu(shared_data, fuzz_dir, smpl_like, name):
    path = shared_data / "mocap" / f"{name}.bvh"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    text = _cmu_text(path)
    assert read_bvh(_write(fuzz_dir, text, "cut.bvh")).num_frames == CMU_FRAMES

    @settings(max_examples=120, **FUZZ)
    @given(mutated=mutations(text))
    def check(mutated):
        _read_and_retarget(_write(fuzz_dir, mutated), smpl_like)

    check()


# Rest OFFSETs that make bone directions vanish or coincide (zero, tiny, along the axes) or are huge;
# the simplest example, every OFFSET zero, comes first.
OFFSET = st.one_of(
    st.sampled_from(
        [(0, 0, 0), (1e-9, 0, 0), (0, 1, 0), (0, -1, 0), (1, 0, 0), (-1, 0, 0), (0, 0, 1)]
    ),
    st.tuples(*[st.floats(-1e9, 1e9, allow_subnormal=False)] * 3),
)


@settings(max_examples=80, **FUZZ)
@given(offsets=st.lists(OFFSET, min_size=len(SKELETON), max_size=len(SKELETON)))
def test_degenerate_rest_offsets(fuzz_dir, smpl_like, offsets):
    """Zero-length, parallel or huge bones never reach scipy or LinAlg errors."""
    named = dict(zip([n for n, _, _ in SKELETON], offsets, strict=True))
    _read_and_retarget(_write(fuzz_dir, bvh_text(offsets=named)), smpl_like)


# --- Property (c): motion npz files ----------------------------------------------------------

DTYPES = [
    np.dtype(d)
    for d in (
        np.float64,
        np.float32,
        np.float16,
        ">f8",
        np.int64,
        np.uint8,
        np.bool_,
        np.complex128,
        "<U6",
        "S3",
        [("a", "<i4"), ("b", "<i2")],
    )
]
SHAPES = hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=4)
FIELDS = ["poses", "transl", "fps", "joint_names", "body_hash", "name", "extra"]


HEADER_CHARS = "{}()[]:,'\"\\ <f8descrshapeFalse0123456789\n#"


def _npy_with_header(header: str) -> bytes:
    """A version 1.0 .npy member whose header text is ``header`` (padded as numpy pads it)."""
    raw = header.encode("utf-8")[:5000]
    raw += b" " * (-(10 + len(raw) + 1) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + len(raw).to_bytes(2, "little") + raw + bytes(24)


def _elements(dtype: np.dtype) -> st.SearchStrategy:
    """Any value of ``dtype``; no subnormal floats, since fite.runtime flushes them to zero."""
    return (
        hnp.from_dtype(dtype, allow_subnormal=False)
        if dtype.kind in "fc"
        else hnp.from_dtype(dtype)
    )


def _valid_fields(T: int = 3, J: int = 2) -> dict[str, np.ndarray]:
    return {
        "poses": np.zeros((T, J, 3)),
        "transl": np.zeros((T, 3)),
        "fps": np.float64(30.0),
        "joint_names": np.array([f"j{i}" for i in range(J)]),
        "body_hash": np.array("0" * 16),
        "name": np.array("m"),
    }


@st.composite
def npz_files(draw) -> bytes:
    """npz bytes: a valid motion with fields replaced, dropped or added, or a broken file."""
    kind = draw(
        st.sampled_from(
            ["fields", "fields", "fields", "npy", "zip", "header", "object", "corrupt", "bytes"]
        )
    )
    buf = io.BytesIO()
    if kind == "bytes":
        return draw(st.binary(max_size=400))
    if kind == "npy":  # a .npy file named .npz
        np.save(buf, draw(hnp.arrays(np.float64, SHAPES, elements=_elements(np.dtype(np.float64)))))
        return buf.getvalue()
    if kind == "header":  # .npy magic, then a header that is no dict literal
        with zipfile.ZipFile(buf, "w") as zf:
            zf.writestr("poses.npy", _npy_with_header(draw(st.text(HEADER_CHARS, max_size=80))))
        return buf.getvalue()
    if kind == "zip":  # a zip, but not of .npy members
        with zipfile.ZipFile(buf, "w") as zf:
            for name in draw(
                st.lists(st.sampled_from(FIELDS + ["poses.npy", "a.txt"]), max_size=4, unique=True)
            ):
                zf.writestr(name, draw(st.binary(max_size=60)))
        return buf.getvalue()
    fields = _valid_fields(draw(st.integers(0, 4)), draw(st.integers(0, 3)))
    if kind == "object":  # needs pickle to load
        fields[draw(st.sampled_from(FIELDS))] = np.array([{"a": 1}, None], dtype=object)
    else:
        for key in draw(st.lists(st.sampled_from(FIELDS), max_size=3)):
            if draw(st.booleans()):
                fields.pop(key, None)
            else:
                dtype = draw(st.sampled_from(DTYPES))
                fields[key] = draw(hnp.arrays(dtype, SHAPES, elements=_elements(dtype)))
    (np.savez_compressed if draw(st.booleans()) else np.savez)(buf, **fields)
    data = bytearray(buf.getvalue())
    if kind == "corrupt" and data:
        for _ in range(draw(st.integers(1, 4))):
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
        data = data[: draw(st.integers(0, len(data)))]
    return bytes(data)


@settings(max_examples=250, **FUZZ)
@given(data=npz_files())
def test_motion_npz(fuzz_dir, data):
    path = _write(fuzz_dir, data, "m.npz")
    try:
        seq = MotionSequence.load(path)
    except FiteError:
        return
    assert seq.poses.dtype == torch.float64 and seq.poses.shape[0] >= 1
    assert np.isfinite(seq.poses.numpy()).all()


# --- Memory bounds ---------------------------------------------------------------------------


def _refuse_quickly(fn, match: str) -> None:
    """``fn`` raises a DataError matching ``match`` within MAX_REFUSE_S and MAX_PEAK_BYTES."""
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(DataError, match=match):
            fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert time.perf_counter() - t0 < MAX_REFUSE_S
    assert peak < MAX_PEAK_BYTES, f"peak {peak / 2**20:.0f} MiB"


def test_huge_frame_count_is_refused_without_allocating(tmp_path):
    path = _write(tmp_path, bvh_text().replace(f"Frames: {NUM_FRAMES}", "Frames: 1000000000000"))
    _refuse_quickly(
        lambda: read_bvh(path), r"m\.bvh:\d+: field 'Frames' is '1000000000000'; .* 1 to 4"
    )


def test_huge_channel_count_is_refused(tmp_path):
    path = _write(tmp_path, bvh_text().replace("CHANNELS 3", "CHANNELS 1000000000000", 1))
    _refuse_quickly(
        lambda: read_bvh(path), r"found '1000000000000'; expected a channel count of 0 to 6"
    )


def test_channel_less_joints_cannot_multiply_memory(tmp_path):
    """Frames × joints is bounded by the file's length, even where joints carry no values."""
    joints = "\n".join(f"JOINT j{i}\n{{\nOFFSET 0 0 0\n}}" for i in range(1000))
    text = (
        f"HIERARCHY\nROOT r\n{{\nOFFSET 0 0 0\nCHANNELS 1 Xposition\n{joints}\n}}\n"
        f"MOTION\nFrames: 1000\nFrame Time: 0.01\n" + "0\n" * 1000
    )
    path = _write(tmp_path, text)
    _refuse_quickly(lambda: read_bvh(path), r"1000 frames of 1001 joints need \d+ MiB")


def test_npz_header_claiming_huge_array_is_refused(tmp_path):
    """A .npy header claiming 10^12 float64 in a stored member is refused before numpy allocates."""
    head = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        head, {"descr": "<f8", "fortran_order": False, "shape": (10**12, 24, 3)}
    )
    fields = {k: v for k, v in _valid_fields().items() if k != "poses"}
    buf = io.BytesIO()
    np.savez(buf, **fields)
    with zipfile.ZipFile(buf, "a") as zf:
        zf.writestr("poses.npy", head.getvalue() + b"\0" * 64)
    path = _write(tmp_path, buf.getvalue(), "m.npz")
    _refuse_quickly(
        lambda: MotionSequence.load(path),
        r"m\.npz: field 'poses' claims shape \(1000000000000, 24, 3\)",
    )


def test_npz_zip_directory_lying_about_size_is_refused(tmp_path):
    """A central directory claiming 2 GiB for a small stored member is refused before reading it."""
    buf = io.BytesIO()
    np.savez(buf, **_valid_fields())
    data = bytearray(buf.getvalue())
    entry = data.index(b"PK\x01\x02")  # first central directory entry
    while data[entry + 46 : entry + 55] != b"poses.npy":
        entry = data.index(b"PK\x01\x02", entry + 4)
    data[entry + 24 : entry + 28] = (2**31).to_bytes(4, "little")  # its uncompressed size
    path = _write(tmp_path, bytes(data), "m.npz")
    _refuse_quickly(
        lambda: MotionSequence.load(path), r"m\.npz: member 'poses\.npy' claims 2147483648 bytes"
    )


# --- Known cases -----------------------------------------------------------------------------


def _bvh(tmp_path, text):
    return read_bvh(_write(tmp_path, text))


@pytest.mark.parametrize(
    "edit, match",
    [
        (
            ("Frame Time: 0.0333333", "Frame Time: 0"),
            r"m\.bvh:\d+: field 'Frame Time' is '0'; expected 1e-06 to 60",
        ),
        (("Frame Time: 0.0333333", "Frame Time: -0.01"), r"field 'Frame Time' is '-0.01'"),
        (("Frame Time: 0.0333333", "Frame Time: inf"), r"field 'Frame Time' is 'inf'"),
        (("Frame Time: 0.0333333", "Frame Time: 1e300"), r"field 'Frame Time' is '1e300'"),
        (("Frame Time: 0.0333333", "Frame Time: ٣"), r"field 'Frame Time' is '٣'"),
        (("Frames: 4", "Frames: ٣"), r"field 'Frames' is '٣'; expected a whole number"),
        (("Frames: 4", "Frames: 0"), r"field 'Frames' is '0'"),
        (("CHANNELS 3", "CHANNELS ²"), r"found '²'; expected a channel count"),
        (("CHANNELS 3", "CHANNELS ٣"), r"found '٣'; expected a channel count"),
        (
            ("OFFSET 0 -7 0", "OFFSET 0 -٧ 0"),
            r"found '-٧'; expected a number within ±1e\+09 in the OFFSET of joint 'LeftLeg'",
        ),
        (("OFFSET 0 -7 0", "OFFSET 0 nan 0"), r"found 'nan'; expected a number .* joint 'LeftLeg'"),
        (("OFFSET 0 -7 0", "OFFSET 0 inf 0"), r"found 'inf'; expected a number"),
        (("OFFSET 0 -7 0", "OFFSET 0 1e999 0"), r"found '1e999'; expected a number"),
        (("OFFSET 0 -7 0", "OFFSET 0 1_0 0"), r"found '1_0'; expected a number"),
        (("MOTION", "MOTON"), r"m\.bvh: no 'MOTION' line"),
    ],
    ids=[
        "frame-time-0",
        "frame-time-negative",
        "frame-time-inf",
        "frame-time-huge",
        "frame-time-arabic",
        "frames-arabic",
        "frames-0",
        "channels-superscript",
        "channels-arabic",
        "offset-arabic",
        "offset-nan",
        "offset-inf",
        "offset-overflow",
        "offset-underscore",
        "no-motion",
    ],
)
def test_known_bad_header(tmp_path, edit, match):
    text = bvh_text()
    assert edit[0] in text
    with pytest.raises(DataError, match=match):
        _bvh(tmp_path, text.replace(edit[0], edit[1], 1))


@pytest.mark.parametrize(
    "value, match",
    [
        ("nan", r"frame 1 holds nan in column 2; expected finite values within ±1e\+09"),
        ("-inf", r"frame 1 holds -inf in column 2"),
        ("1e999", r"frame 1 holds inf in column 2; expected finite values within ±1e\+09"),
        ("1e10", r"frame 1 holds 1e\+10 in column 2"),
        ("٣", r"frame 1 holds '٣'; expected ASCII numbers"),
        ("1_0", r"frame 1 holds '1_0'; expected ASCII numbers"),
        ("1.2.3", r"frame 1 holds a non-number"),
    ],
    ids=["nan", "inf", "overflow", "huge", "arabic", "underscore", "two-points"],
)
def test_known_bad_values(tmp_path, value, match):
    lines = bvh_text().splitlines()
    first = lines.index("MOTION") + 3
    row = lines[first + 1].split()
    row[2] = value
    lines[first + 1] = " ".join(row)
    with pytest.raises(DataError, match=rf"m\.bvh:{first + 2}: {match}"):
        _bvh(tmp_path, "\n".join(lines) + "\n")


def test_channel_count_mismatch(tmp_path):
    lines = bvh_text().splitlines()
    first = lines.index("MOTION") + 3
    C = len(lines[first].split())
    lines[first + 2] += " 1.0"
    with pytest.raises(
        DataError, match=rf"m\.bvh:{first + 3}: frame 2 has {C + 1} values; expected {C}"
    ):
        _bvh(tmp_path, "\n".join(lines) + "\n")


def test_valid_tiny_bvh_retargets(tmp_path, smpl_like):
    bvh = _bvh(tmp_path, bvh_text())
    assert bvh.num_frames == NUM_FRAMES and bvh.num_joints == len(SKELETON)
    seq = retarget_bvh(bvh, smpl_like)
    assert seq.poses.shape == (NUM_FRAMES, smpl_like.num_joints, 3)
    assert np.isfinite(seq.poses.numpy()).all()


def test_zero_offsets_are_a_data_error(tmp_path, smpl_like):
    """All-zero OFFSETs are a DataError naming the zero leg length, not a LinAlgError from the SVD."""
    bvh = _bvh(tmp_path, bvh_text(offsets={n: (0, 0, 0) for n, _, _ in SKELETON}))
    with pytest.raises(DataError, match=r"m\.bvh: rest leg length .* is 0 BVH units"):
        retarget_bvh(bvh, smpl_like)


def test_parallel_shoulders_fall_back(tmp_path, smpl_like):
    """A shoulder line along the spine spans no frame; the spine's own direction aligns instead."""
    up = {
        "LeftShoulder": (0, 1, 0),
        "LeftArm": (0, 1, 0),
        "RightShoulder": (0, 2, 0),
        "RightArm": (0, 1, 0),
    }
    seq = retarget_bvh(_bvh(tmp_path, bvh_text(offsets=up)), smpl_like)
    assert np.isfinite(seq.poses.numpy()).all()


def test_missing_left_leg_is_a_data_error(tmp_path, smpl_like):
    leg = {"LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase"}
    bvh = _bvh(tmp_path, bvh_text(skeleton=[j for j in SKELETON if j[0] not in leg]))
    with pytest.raises(
        DataError,
        match=r"m\.bvh: no BVH joint for body joint\(s\) left_hip \(LeftUpLeg\), "
        r"left_knee \(LeftLeg\), left_ankle \(LeftFoot\) in motionbuilder",
    ):
        retarget_bvh(bvh, smpl_like)


def test_missing_hand_is_a_warning(tmp_path, smpl_like, caplog):
    bvh = _bvh(tmp_path, bvh_text(skeleton=[j for j in SKELETON if j[0] != "LeftFingerBase"]))
    with caplog.at_level(logging.WARNING, logger="fite.motion.retarget"):
        seq = retarget_bvh(bvh, smpl_like)
    assert any("left_hand" in r.getMessage() and "m.bvh" in r.getMessage() for r in caplog.records)
    np.testing.assert_array_equal(seq.poses[:, smpl_like.joint_index("left_hand")].numpy(), 0.0)


def test_in_memory_bvh_is_validated(tmp_path, smpl_like):
    bvh = _bvh(tmp_path, bvh_text())
    R = bvh.rotations.copy()
    R[1, 3, 0, 0] = np.nan
    with pytest.raises(NonFiniteError, match=r"m\.bvh: field 'rotations' contains NaN"):
        retarget_bvh(replace(bvh, rotations=R), smpl_like)
    with pytest.raises(DataError, match=r"field 'rotations' holds matrices that are not rotations"):
        retarget_bvh(replace(bvh, rotations=np.zeros_like(R)), smpl_like)
    with pytest.raises(DataError, match=r"field 'frame_time' is 0"):
        retarget_bvh(replace(bvh, frame_time=0.0), smpl_like)


def test_resample_is_bounded():
    seq = MotionSequence(
        torch.zeros(5, 2, 3, dtype=torch.float64),
        torch.zeros(5, 3, dtype=torch.float64),
        1e-3,
        ("a", "b"),
        "0" * 16,
    )
    with pytest.raises(DataError, match=r"m\.bvh: resampling 5 frames from 0\.001 to 30 fps"):
        resample_sequence(seq, 30.0, where="m.bvh")


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda p: p.write_bytes(_npy_bytes(np.zeros(3))), r"is a single \.npy array, not an \.npz archive"),
        (lambda p: zipfile.ZipFile(p, "w").close(), r"missing field\(s\) poses, transl"),
        (lambda p: _zip_with(p, {"poses.npy": b"not an array"}), r"not a readable npz file"),
        (
            lambda p: _zip_with(p, {"poses.npy": _npy_with_header("{'descr': '<f8', '''")}),
            r"not a readable npz file \(TokenError",
        ),
        (
            lambda p: np.savez(
                p, **{**_valid_fields(), "poses": np.array([None, {}], dtype=object)}
            ),
            r"field 'poses' needs pickle to load",
        ),
        (
            lambda p: np.savez(p, **{**_valid_fields(), "poses": np.zeros((3, 2, 3), complex)}),
            r"field 'poses' has dtype complex128; expected real numbers",
        ),
        (
            lambda p: np.savez(p, **{**_valid_fields(), "fps": np.array([30.0, 60.0])}),
            r"field 'fps' has shape \(2,\); expected a scalar",
        ),
        (
            lambda p: np.savez(p, **{**_valid_fields(), "joint_names": np.arange(2)}),
            r"field 'joint_names' has dtype int64; expected strings",
        ),
        (
            lambda p: np.savez(p, **{**_valid_fields(), "transl": np.full((3, 3), np.inf)}),
            r"field 'transl' contains NaN or Inf",
        ),
        (lambda p: np.savez(p, **_valid_fields(T=0)), r"at least one frame"),
        (
            lambda p: np.savez(p, **{**_valid_fields(), "fps": np.float64(0)}),
            r"field 'fps' is 0\.0",
        ),
    ],
    ids=[
        "npy-renamed",
        "empty-zip",
        "member-not-npy",
        "header-unclosed-string",
        "object",
        "complex",
        "fps-vector",
        "names-int",
        "transl-inf",
        "no-frames",
        "fps-zero",
    ],
)
def test_known_bad_npz(tmp_path, make, match):
    path = tmp_path / "m.npz"
    make(path)
    with pytest.raises(DataError, match=rf"m\.npz: .*{match}"):
        MotionSequence.load(path)


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def _zip_with(path: Path, members: dict[str, bytes]) -> None:
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)


def test_valid_npz_round_trip(tmp_path):
    seq = MotionSequence(
        torch.rand(3, 2, 3, dtype=torch.float64),
        torch.rand(3, 3, dtype=torch.float64),
        30.0,
        ("a", "b"),
        "0" * 16,
        "walk",
    )
    seq.save(tmp_path / "m.npz")
    back = MotionSequence.load(tmp_path / "m.npz")
    assert (
        torch.equal(back.poses, seq.poses)
        and back.joint_names == ("a", "b")
        and back.name == "walk"
    )


def test_unreadable_bvh_paths(tmp_path):
    with pytest.raises(DataError, match="cannot read the BVH file"):
        read_bvh(tmp_path)  # a folder
    with pytest.raises(DataError, match="cannot read the BVH file"):
        read_bvh(str(tmp_path / "a\0b.bvh"))
