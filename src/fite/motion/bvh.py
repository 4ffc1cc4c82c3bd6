"""BVH motion-capture files: a strict reader into local rotation matrices, and BVH forward kinematics.

A BVH file holds a joint hierarchy (OFFSET, CHANNELS, End Site) and one line of channel values per
frame. Rotation channels compose in the order written, intrinsically, for column vectors:
``Zrotation Yrotation Xrotation`` means R = Rz·Ry·Rx. Position channels replace the joint's OFFSET
(the usual reading of root ``Xposition Yposition Zposition``). Everything stays in file units and
in the file's axes; ``fite.motion.retarget`` converts to a body. Values are numpy float64 arrays.
The reader trusts no count in the file: ``Frames:``, ``CHANNELS`` and the arrays they imply are
bounded by what the file holds before anything is allocated, numbers must be ASCII and within
±``VALUE_LIMIT``, and the frame time within ``FRAME_TIME_RANGE_S``.
"""

from __future__ import annotations

import logging
import os
import re
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from fite.errors import DataError, NonFiniteError

log = logging.getLogger(__name__)

ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
FPS_SNAP_RTOL = 1e-4  # ".0083333" is 120 fps written with 5 digits; snap rates that close to an integer
# Bounds on what a file may claim, checked before anything is allocated from the claim.
FRAME_TIME_RANGE_S = (1e-6, 60.0)  # 1 MHz to one frame a minute; outside, resampling to 30 fps blows up
VALUE_LIMIT = 1e9  # |OFFSET| and |channel value|: no unit or angle is that large; keeps FK far from overflow
ROTATION_TOL = 1e-6  # |R·Rᵀ − I|: Euler products reach ~1e-15; room for rotations stored in float32
OUTPUT_BYTES_PER_CELL = 96  # float64 (3, 3) rotation + (3,) translation per frame and joint
# Output bytes allowed per file byte: a channel value takes >= 2 bytes ("0 "), so a file whose joints
# all have channels needs <= 48; the floor leaves room for small files with channel-less joints.
OUTPUT_PER_FILE_BYTE, OUTPUT_FLOOR_BYTES = 64, 64 * 2**20
_INT = re.compile(r"[0-9]+")  # ASCII only: str.isdigit and int() also take '²' and '٣'
_FLOAT = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")  # no nan, inf, '_'
_NOT_FRAME_CHAR = re.compile(r"[^0-9eE+\-.\s]", re.ASCII)  # not in an ASCII number (error path)
_TOKEN = re.compile(r"\S+", re.ASCII)


@dataclass(frozen=True, eq=False)
class BvhMotion:
    """A parsed BVH file.

    Attributes:
        names: J joint names in file order (parents precede children).
        parents: (J,) int64 parent index per joint, −1 for the root.
        offsets: (J, 3) float64 rest offsets from the parent joint, file units.
        channels: per joint, the channel names in file order (e.g. ``("Zrotation", "Xrotation")``).
        end_site_parents: (E,) int64 joint owning each End Site.
        end_site_offsets: (E, 3) float64 End Site offsets from their joint, file units.
        frame_time: seconds per frame, as written in the file.
        rotations: (T, J, 3, 3) float64 local rotation matrices (identity where a joint has no
            rotation channels).
        translations: (T, J, 3) float64 local translations: the OFFSET, or the position channels
            where a joint has them.
        path: the file it was read from ("" when built in memory).
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    end_site_parents: np.ndarray
    end_site_offsets: np.ndarray
    frame_time: float
    rotations: np.ndarray
    translations: np.ndarray
    path: str = ""

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def fps(self) -> float:
        """Frames per second, snapped to an integer when the written frame time rounds to one."""
        fps = 1.0 / self.frame_time
        near = round(fps)
        return float(near) if near > 0 and abs(fps - near) <= FPS_SNAP_RTOL * fps else fps

    @property
    def root_positions(self) -> np.ndarray:
        """(T, 3) root joint positions, file units."""
        return self.translations[:, 0]

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise DataError(f"{self.path or 'bvh'}: no joint named {name!r}") from None

    def children(self, j: int) -> list[int]:
        return [k for k, p in enumerate(self.parents.tolist()) if p == j]

    def validate(self) -> BvhMotion:
        """Check shapes, parent order, frame time and values (a BvhMotion may be built in memory).

        Raises:
            DataError: naming ``path`` and the field that is inconsistent or out of range.
            NonFiniteError: an array holds NaN or Inf.
        """
        where, J, E = self.path or "bvh", len(self.names), len(self.end_site_parents)
        T = self.rotations.shape[0] if self.rotations.ndim == 4 else -1
        for field, shape in (("parents", (J,)), ("offsets", (J, 3)), ("end_site_offsets", (E, 3)),
                             ("rotations", (T, J, 3, 3)), ("translations", (T, J, 3))):
            if getattr(self, field).shape != shape or T < 1 or J < 1:
                raise DataError(f"{where}: field {field!r} has shape {getattr(self, field).shape}; "
                                f"expected {shape} with T >= 1 frames and J = {J} joints >= 1")
        if self.parents[0] != -1 or not all(0 <= p < j for j, p in enumerate(self.parents.tolist()[1:], 1)):
            raise DataError(f"{where}: field 'parents' is {self.parents.tolist()}; expected -1 for the "
                            "first joint and an earlier joint for every other")
        lo, hi = FRAME_TIME_RANGE_S
        if not lo <= self.frame_time <= hi:
            raise DataError(f"{where}: field 'frame_time' is {self.frame_time} s; expected {lo:g} to {hi:g} s")
        for field in ("offsets", "end_site_offsets", "translations", "rotations"):
            x = getattr(self, field)
            if not np.isfinite(x).all():
                raise NonFiniteError(f"{where}: field {field!r} contains NaN or Inf; expected finite values")
            if x.size and np.abs(x).max() > VALUE_LIMIT:
                raise DataError(f"{where}: field {field!r} holds {np.abs(x).max():g}; expected values "
                                f"within ±{VALUE_LIMIT:g}")
        R = self.rotations
        err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max()
        if err > ROTATION_TOL or (np.linalg.det(R) <= 0).any():
            raise DataError(f"{where}: field 'rotations' holds matrices that are not rotations "
                            f"(|R·Rᵀ − I| up to {err:.2g}); expected orthonormal matrices with det 1")
        return self

    def select(self, frames: slice) -> BvhMotion:
        """The frames ``frames`` (a slice with positive step); frame_time grows with the step."""
        step = frames.step or 1
        if step <= 0:
            raise DataError(f"{self.path or 'bvh'}: frame step must be positive; got {step}")
        rot, tr = self.rotations[frames], self.translations[frames]
        if len(rot) == 0:
            raise DataError(f"{self.path or 'bvh'}: frame selection {frames} of {self.num_frames} frames is empty")
        return replace(self, rotations=rot, translations=tr, frame_time=self.frame_time * step)

    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions with every channel at zero (bones along their OFFSETs)."""
        pos = np.zeros((self.num_joints, 3))
        for j, p in enumerate(self.parents.tolist()):
            pos[j] = self.offsets[j] + (pos[p] if p >= 0 else 0.0)
        return pos

    def world(self) -> tuple[np.ndarray, np.ndarray]:
        """BVH forward kinematics.

        Returns:
            W: (T, J, 3, 3) world rotations of the joints (relative to the rest pose).
            x: (T, J, 3) world joint positions, file units.
        """
        T, J = self.rotations.shape[:2]
        W = np.zeros((T, J, 3, 3))
        x = np.zeros((T, J, 3))
        for j, p in enumerate(self.parents.tolist()):  # a loop over joints; frames are batched
            if p < 0:
                W[:, j], x[:, j] = self.rotations[:, j], self.translations[:, j]
            else:
                W[:, j] = W[:, p] @ self.rotations[:, j]
                x[:, j] = x[:, p] + (W[:, p] @ self.translations[:, j, :, None])[..., 0]
        return W, x


def _show(tok: str) -> str:
    """``tok`` quoted for a one-line message, cut at 40 characters."""
    return repr(tok) if len(tok) <= 40 else repr(tok[:40]) + "..."


class _Tokens:
    """Whitespace tokens of the hierarchy with their 1-based line numbers."""

    def __init__(self, lines: list[str], where: str):
        self.items = [(tok, i + 1) for i, line in enumerate(lines) for tok in line.split()]
        self.pos = 0
        self.where = where

    def error(self, msg: str, line: int | None = None) -> DataError:
        if line is None:
            line = self.items[min(self.pos, len(self.items) - 1)][1] if self.items else 1
        return DataError(f"{self.where}:{line}: {msg}")

    def next(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            raise self.error(f"file ends early; expected {what}")
        tok = self.items[self.pos]
        self.pos += 1
        return tok

    def expect(self, word: str) -> int:
        tok, line = self.next(repr(word))
        if tok != word:
            raise self.error(f"found {_show(tok)}; expected {word!r}", line)
        return line

    def floats(self, n: int, what: str) -> np.ndarray:
        vals = []
        for _ in range(n):
            tok, line = self.next(what)
            if not _FLOAT.fullmatch(tok) or not abs(float(tok)) <= VALUE_LIMIT:
                raise self.error(f"found {_show(tok)}; expected a number within ±{VALUE_LIMIT:g} in {what}", line)
            vals.append(float(tok))
        return np.array(vals)

    def peek(self) -> str | None:
        return self.items[self.pos][0] if self.pos < len(self.items) else None


def _parse_hierarchy(tk: _Tokens) -> dict:
    names, parents, offsets, channels, es_par, es_off = [], [], [], [], [], []
    tk.expect("HIERARCHY")
    tk.expect("ROOT")
    stack: list[int] = []  # open joints; -2 marks an End Site block
    pending_parent = -1
    while True:
        name, line = tk.next("a joint name")
        j = len(names)
        names.append(name)
        parents.append(pending_parent)
        tk.expect("{")
        tk.expect("OFFSET")
        offsets.append(tk.floats(3, f"the OFFSET of joint {_show(name)}"))
        if tk.peek() == "CHANNELS":
            tk.next("CHANNELS")
            n_tok, n_line = tk.next("a channel count")
            max_n = len(ROTATION_CHANNELS + POSITION_CHANNELS)
            if not (_INT.fullmatch(n_tok) and len(n_tok) <= 3 and int(n_tok) <= max_n):
                raise tk.error(f"found {_show(n_tok)}; expected a channel count of 0 to {max_n} for "
                               f"joint {_show(name)}", n_line)
            chans = tuple(tk.next("a channel name")[0] for _ in range(int(n_tok)))
            bad = [c for c in chans if c not in ROTATION_CHANNELS + POSITION_CHANNELS]
            if bad or len(set(chans)) != len(chans):
                raise tk.error(f"joint {_show(name)} has channels {_show(' '.join(chans))}; expected distinct "
                               "X/Y/Z rotation and position channels", n_line)
        else:
            chans = ()
        channels.append(chans)
        stack.append(j)
        # Children, End Sites and closing braces until this joint's level is done.
        while True:
            tok, line = tk.next("'JOINT', 'End Site' or '}'")
            if tok == "JOINT":
                pending_parent = stack[-1]
                break
            if tok == "End":
                tk.expect("Site")
                tk.expect("{")
                tk.expect("OFFSET")
                es_par.append(stack[-1])
                es_off.append(tk.floats(3, f"the End Site OFFSET of joint {_show(names[stack[-1]])}"))
                tk.expect("}")
            elif tok == "}":
                stack.pop()
                if not stack:
                    return dict(names=names, parents=parents, offsets=offsets, channels=channels,
                                es_par=es_par, es_off=es_off)
            else:
                raise tk.error(f"found {_show(tok)}; expected 'JOINT', 'End Site' or '}}'", line)


def _header_value(line: str, key: str, where: str, lineno: int) -> str:
    if not line.strip().startswith(key):
        raise DataError(f"{where}:{lineno}: found {line.strip()[:40]!r}; expected '{key} ...'")
    return line.split(":", 1)[1].strip()


def _read_header(lines: list[str], motion_at: int, where: str) -> tuple[int, float]:
    """Frame count and frame time after 'MOTION', bounded by the frame lines the file holds."""
    if motion_at + 2 >= len(lines):
        raise DataError(f"{where}:{motion_at + 1}: file ends after 'MOTION'; expected 'Frames:' and 'Frame Time:'")
    n_tok = _header_value(lines[motion_at + 1], "Frames:", where, motion_at + 2)
    t_tok = _header_value(lines[motion_at + 2], "Frame Time:", where, motion_at + 3)
    present = len(lines) - motion_at - 3
    n = int(n_tok) if _INT.fullmatch(n_tok) and len(n_tok) <= 20 else -1
    if not 1 <= n <= present:
        raise DataError(f"{where}:{motion_at + 2}: field 'Frames' is {n_tok[:40]!r}; expected a whole "
                        f"number from 1 to {present}, the frame lines that follow")
    lo, hi = FRAME_TIME_RANGE_S
    frame_time = float(t_tok) if _FLOAT.fullmatch(t_tok) else float("nan")
    if not lo <= frame_time <= hi:
        raise DataError(f"{where}:{motion_at + 3}: field 'Frame Time' is {t_tok[:40]!r}; expected "
                        f"{lo:g} to {hi:g} seconds")
    return n, frame_time


def _bad_frame(data: list[str], first: int, C: int, where: str) -> DataError:
    """The error for the first malformed frame line (error path only)."""
    for k, ln in enumerate(data):
        row = ln.split()
        if len(row) != C:
            return DataError(f"{where}:{first + k + 1}: frame {k} has {len(row)} values; expected {C} "
                             f"(the channel count of the hierarchy)")
        try:
            np.array(row, dtype=np.float64)
        except ValueError as e:
            return DataError(f"{where}:{first + k + 1}: frame {k} holds a non-number ({e})")
    return DataError(f"{where}:{first + 1}: frame values cannot be read")  # not reached


def _read_values(data: list[str], first: int, C: int, where: str) -> np.ndarray:
    """(T, C) float64 channel values of the frame lines; ASCII numbers within ±VALUE_LIMIT only."""
    block = "\n".join(data)
    if not block.isascii() or "_" in block:  # numpy, like float(), reads '1_0' and digits such as '٣'
        bad = _NOT_FRAME_CHAR.search(block)  # nan and inf parse, and fail the range check below
        k = block.count("\n", 0, bad.start())
        tok = next(m.group() for m in _TOKEN.finditer(block, block.rfind("\n", 0, bad.start()) + 1)
                   if m.end() > bad.start())
        raise DataError(f"{where}:{first + k + 1}: frame {k} holds {tok[:40]!r}; expected ASCII numbers")
    try:
        values = np.array(block.split(), dtype=np.float64)
    except ValueError:
        raise _bad_frame(data, first, C, where) from None
    if values.size != len(data) * C:
        raise _bad_frame(data, first, C, where)
    values = values.reshape(len(data), C)
    ok = np.abs(values) <= VALUE_LIMIT  # also False for values that overflowed to inf ('1e999')
    if not ok.all():
        k, c = (int(i) for i in np.argwhere(~ok)[0])
        raise DataError(f"{where}:{first + k + 1}: frame {k} holds {values[k, c]:g} in column {c}; "
                        f"expected finite values within ±{VALUE_LIMIT:g}")
    return values


def _frame_rotations(values: np.ndarray, channels, num_cols: np.ndarray) -> tuple[np.ndarray, list]:
    """Rotation matrices and position-channel columns per joint from the (T, C) value table."""
    T = values.shape[0]
    R = np.broadcast_to(np.eye(3), (T, len(channels), 3, 3)).copy()
    pos_cols = []
    for j, chans in enumerate(channels):
        start = int(num_cols[j])
        rot = [(c[0], start + k) for k, c in enumerate(chans) if c in ROTATION_CHANNELS]
        if rot:
            seq = "".join(axis for axis, _ in rot)  # upper case: intrinsic, R = R_1 · R_2 · R_3
            angles = values[:, [col for _, col in rot]]
            R[:, j] = Rotation.from_euler(seq, angles, degrees=True).as_matrix().reshape(T, 3, 3)
        pos_cols.append({c[0]: start + k for k, c in enumerate(chans) if c in POSITION_CHANNELS})
    return R, pos_cols


def read_bvh(path: str | os.PathLike) -> BvhMotion:
    """Read a BVH file.

    Args:
        path: a ``.bvh`` file.

    Returns:
        BvhMotion with (T, J, 3, 3) local rotations and (T, J, 3) local translations, file units.

    Raises:
        DataError: the file is missing or malformed, or claims more frames, channels or memory than
            it holds; the message names the file, the line and the field.
    """
    path = Path(path)
    where = str(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except (OSError, ValueError) as e:  # ValueError: a NUL byte in the path
        raise DataError(f"{where}: cannot read the BVH file ({getattr(e, 'strerror', None) or e})") from e
    lines = text.splitlines()
    motion_at = next((i for i, ln in enumerate(lines) if ln.strip() == "MOTION"), None)
    if motion_at is None:
        raise DataError(f"{where}: no 'MOTION' line; not a BVH file")
    tk = _Tokens(lines[:motion_at], where)
    h = _parse_hierarchy(tk)
    dup = sorted(n for n, k in Counter(h["names"]).items() if k > 1)
    if dup:
        raise DataError(f"{where}: joint name(s) {', '.join(dup[:5])[:200]} appear more than once in the hierarchy")
    if tk.peek() is not None:
        raise tk.error(f"found {_show(tk.peek())} after the hierarchy; expected 'MOTION'")
    num_frames, frame_time = _read_header(lines, motion_at, where)

    counts = np.array([len(c) for c in h["channels"]])
    num_cols = np.concatenate([[0], np.cumsum(counts)])
    C, J = int(num_cols[-1]), len(h["names"])
    if C == 0:
        raise DataError(f"{where}: field 'CHANNELS' is absent or 0 for every joint; expected channels to animate")
    need, cap = num_frames * J * OUTPUT_BYTES_PER_CELL, max(OUTPUT_FLOOR_BYTES, OUTPUT_PER_FILE_BYTE * len(text))
    if need > cap:  # joints without channels cost memory that no value in the file pays for
        raise DataError(f"{where}: {num_frames} frames of {J} joints need {need / 2**20:.0f} MiB from a "
                        f"{len(text)}-character file; expected at most {cap / 2**20:.0f} MiB")
    first = motion_at + 3
    values = _read_values(lines[first:first + num_frames], first, C, where)
    extra = [ln for ln in lines[first + num_frames:] if ln.strip()]
    if extra:
        log.warning("%s: %d lines after the %d declared frames ignored", where, len(extra), num_frames)

    offsets = np.array(h["offsets"], dtype=np.float64).reshape(-1, 3)
    R, pos_cols = _frame_rotations(values, h["channels"], num_cols)
    translations = np.broadcast_to(offsets, (num_frames, *offsets.shape)).copy()
    for j, cols in enumerate(pos_cols):
        for axis, col in cols.items():
            translations[:, j, "XYZ".index(axis)] = values[:, col]
    return BvhMotion(
        names=tuple(h["names"]), parents=np.array(h["parents"], dtype=np.int64), offsets=offsets,
        channels=tuple(h["channels"]), end_site_parents=np.array(h["es_par"], dtype=np.int64),
        end_site_offsets=np.array(h["es_off"], dtype=np.float64).reshape(-1, 3),
        frame_time=frame_time, rotations=R, translations=translations, path=where,
    )
