"""BVH motion-capture files: a strict reader into local rotation matrices, and BVH forward kinematics.

A BVH file holds a joint hierarchy (OFFSET, CHANNELS, End Site) and one line of channel values per
frame. Rotation channels compose in the order written, intrinsically, for column vectors:
``Zrotation Yrotation Xrotation`` means R = Rz·Ry·Rx. Position channels replace the joint's OFFSET
(the usual reading of root ``Xposition Yposition Zposition``). Everything stays in file units and
in the file's axes; ``fite.motion.retarget`` converts to a body. Values are numpy float64 arrays.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from fite.errors import DataError

log = logging.getLogger(__name__)

ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
FPS_SNAP_RTOL = 1e-4  # ".0083333" is 120 fps written with 5 digits; snap rates that close to an integer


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
            raise self.error(f"found {tok!r}; expected {word!r}", line)
        return line

    def floats(self, n: int, what: str) -> np.ndarray:
        vals = []
        for _ in range(n):
            tok, line = self.next(what)
            try:
                vals.append(float(tok))
            except ValueError:
                raise self.error(f"found {tok!r}; expected a number in {what}", line) from None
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
        offsets.append(tk.floats(3, f"the OFFSET of joint {name!r}"))
        if tk.peek() == "CHANNELS":
            tk.next("CHANNELS")
            n_tok, n_line = tk.next("a channel count")
            if not n_tok.isdigit():
                raise tk.error(f"found {n_tok!r}; expected a channel count for joint {name!r}", n_line)
            chans = tuple(tk.next("a channel name")[0] for _ in range(int(n_tok)))
            bad = [c for c in chans if c not in ROTATION_CHANNELS + POSITION_CHANNELS]
            if bad or len(set(chans)) != len(chans):
                raise tk.error(f"joint {name!r} has channels {' '.join(chans)}; expected distinct "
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
                es_off.append(tk.floats(3, f"the End Site OFFSET of joint {names[stack[-1]]!r}"))
                tk.expect("}")
            elif tok == "}":
                stack.pop()
                if not stack:
                    return dict(names=names, parents=parents, offsets=offsets, channels=channels,
                                es_par=es_par, es_off=es_off)
            else:
                raise tk.error(f"found {tok!r}; expected 'JOINT', 'End Site' or '}}'", line)


def _header_value(line: str, key: str, where: str, lineno: int) -> str:
    if not line.strip().startswith(key):
        raise DataError(f"{where}:{lineno}: found {line.strip()[:40]!r}; expected '{key} ...'")
    return line.split(":", 1)[1].strip()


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
        DataError: the file is missing or malformed; the message names the file and the line.
    """
    path = Path(path)
    where = str(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise DataError(f"{where}: cannot read the BVH file ({e.strerror or e})") from e
    lines = text.splitlines()
    motion_at = next((i for i, ln in enumerate(lines) if ln.strip() == "MOTION"), None)
    if motion_at is None:
        raise DataError(f"{where}: no 'MOTION' line; not a BVH file")
    tk = _Tokens(lines[:motion_at], where)
    h = _parse_hierarchy(tk)
    dup = sorted({n for n in h["names"] if h["names"].count(n) > 1})
    if dup:
        raise DataError(f"{where}: joint name(s) {', '.join(dup)} appear more than once in the hierarchy")
    if tk.peek() is not None:
        raise tk.error(f"found {tk.peek()!r} after the hierarchy; expected 'MOTION'")
    if motion_at + 2 >= len(lines):
        raise DataError(f"{where}:{motion_at + 1}: file ends after 'MOTION'; expected 'Frames:' and 'Frame Time:'")
    try:
        num_frames = int(_header_value(lines[motion_at + 1], "Frames:", where, motion_at + 2))
        frame_time = float(_header_value(lines[motion_at + 2], "Frame Time:", where, motion_at + 3))
    except ValueError as e:
        raise DataError(f"{where}:{motion_at + 2}: cannot read the frame count or frame time ({e})") from e
    if num_frames < 1 or not frame_time > 0:
        raise DataError(f"{where}:{motion_at + 2}: Frames {num_frames}, Frame Time {frame_time}; expected positive values")

    counts = np.array([len(c) for c in h["channels"]])
    num_cols = np.concatenate([[0], np.cumsum(counts)])
    C = int(num_cols[-1])
    first = motion_at + 3
    data = lines[first:first + num_frames]
    tokens = " ".join(data).split()
    try:
        values = np.array(tokens, dtype=np.float64)
    except ValueError:
        values = None
    if values is None or values.size != num_frames * C:
        for i, ln in enumerate(data + [""] * (num_frames - len(data))):  # error path only
            row = ln.split()
            if len(row) != C:
                raise DataError(f"{where}:{first + i + 1}: frame {i} has {len(row)} values; expected {C} "
                                f"(the channel count of the hierarchy)")
            try:
                np.array(row, dtype=np.float64)
            except ValueError as e:
                raise DataError(f"{where}:{first + i + 1}: frame {i} holds a non-number ({e})") from None
    values = values.reshape(num_frames, C)
    if not np.isfinite(values).all():
        bad = int(np.argwhere(~np.isfinite(values))[0, 0])
        raise DataError(f"{where}:{first + bad + 1}: frame {bad} holds NaN or Inf")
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
