"""MakeHuman garment files: the ``.mhclo`` binding to the hm08 base mesh and the garment ``.obj``.

A ``.mhclo`` file holds header lines (``name``, ``obj_file``, ``x_scale i j s``, ``y_scale …``,
``z_scale …``, ``z_depth``, ``material``, …), then a ``verts 0`` block with one line per garment
vertex, either ``i1 i2 i3 w1 w2 w3 ox oy oz`` (three hm08 vertices, barycentric weights, an offset
scaled per axis by ``|v[j] − v[i]|_axis / s`` of the matching ``*_scale`` line) or a single index
``i`` (the vertex sits on base vertex i), then optionally ``delete_verts`` listing hm08 vertices
hidden under the garment as indices and inclusive ranges ``a - b``. Everything is in MakeHuman units
(decimetres); this module only parses, :mod:`fite.synth.garments` fits.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fite.errors import DataError

__all__ = ["MhcloBinding", "read_mhclo", "read_obj_polygons", "fit_binding"]

_AXES = {"x_scale": 0, "y_scale": 1, "z_scale": 2}
MAX_BASE_VERTICES = 1 << 17
"""Bound on base-mesh vertex indices: hm08 has 19,158 vertices (helpers included), so a larger index
is a corrupt line; it also bounds the memory that expanding ``delete_verts`` ranges takes."""
MAX_INDEX = 2**31 - 1  # OBJ indices above this are corrupt (and would overflow index arrays)
BARY_SUM_TOL = 1e-3  # MakeHuman writes weights with 5 decimals, so true rows are off by < 2e-5


@dataclass(frozen=True)
class MhcloBinding:
    """A parsed ``.mhclo`` file.

    Attributes:
        path: the ``.mhclo`` file.
        name: the garment name (``name`` line, else the file stem).
        obj_path: the garment ``.obj`` (``obj_file``, relative to the ``.mhclo``).
        refs: (G, 3) int64 hm08 reference vertices per garment vertex (a single reference repeated).
        bary: (G, 3) float64 barycentric weights (1, 0, 0 for a single reference).
        offsets: (G, 3) float64 offsets in scale units (0 for a single reference).
        scales: (3, 3) float64 rows (i, j, s) for x, y, z; a row of −1 where the file has no scale
            line (offset then taken as decimetres).
        delete_verts: (K,) int64 sorted hm08 vertices hidden under the garment.
    """

    path: Path
    name: str
    obj_path: Path
    refs: np.ndarray
    bary: np.ndarray
    offsets: np.ndarray
    scales: np.ndarray
    delete_verts: np.ndarray

    @property
    def num_vertices(self) -> int:
        return int(self.refs.shape[0])


def _numbers(words: list[str], where: str, what: str, cast=float) -> list:
    try:
        out = [cast(w) for w in words]
    except ValueError:
        raise DataError(f"{where}: {what} has a non-numeric value in {' '.join(words)!r}") from None
    if cast is int and any(abs(i) > MAX_INDEX for i in out):
        raise DataError(f"{where}: {what} has an index beyond {MAX_INDEX} in {' '.join(words)!r}")
    return out


def _base_index(i: int, where: str, what: str) -> int:
    if not 0 <= i < MAX_BASE_VERTICES:
        raise DataError(
            f"{where}: {what} {i} is outside [0, {MAX_BASE_VERTICES}); expected a base-mesh vertex"
        )
    return i


def _delete_ranges(words: list[str], where: str) -> list[tuple[int, int]]:
    """``1 2 - 5 9`` → [(1, 1), (2, 5), (9, 9)]; lines hold whole ranges (inclusive pairs)."""
    out, k = [], 0
    while k < len(words):
        a = _base_index(_numbers([words[k]], where, "delete_verts", int)[0], where, "delete_verts")
        if k + 1 < len(words) and words[k + 1] == "-":
            if k + 2 >= len(words):
                raise DataError(f"{where}: delete_verts range '{a} -' has no end")
            b = _base_index(_numbers([words[k + 2]], where, "delete_verts", int)[0], where,
                            "delete_verts")
            if b < a:
                raise DataError(f"{where}: delete_verts range {a} - {b} is reversed")
            out.append((a, b))
            k += 3
        else:
            out.append((a, a))
            k += 1
    return out


def _expand_ranges(ranges: list[tuple[int, int]]) -> np.ndarray:
    """(K,) int64 sorted vertices in inclusive ranges, from a +1/−1 count (no loop per vertex)."""
    if not ranges:
        return np.zeros(0, dtype=np.int64)
    r = np.asarray(ranges, dtype=np.int64)  # (R, 2)
    count = np.zeros(int(r[:, 1].max()) + 2, dtype=np.int64)
    np.add.at(count, r[:, 0], 1)
    np.add.at(count, r[:, 1] + 1, -1)
    return np.flatnonzero(np.cumsum(count) > 0).astype(np.int64, copy=False)


def _check_rows(path: Path, linenos: np.ndarray, refs: np.ndarray, bary: np.ndarray,
                offs: np.ndarray) -> None:
    """Base-mesh references in range, finite values, weights summing to 1; names the bad line."""
    bad_ref = ((refs < 0) | (refs >= MAX_BASE_VERTICES)).any(1)
    bad_value = ~(np.isfinite(bary).all(1) & np.isfinite(offs).all(1))
    sums = bary.sum(1)
    bad_sum = np.abs(sums - 1.0) > BARY_SUM_TOL
    if bad_ref.any():
        k = int(np.argmax(bad_ref))
        raise DataError(f"{path}:{linenos[k]}: vertex line references base vertices "
                        f"{refs[k].tolist()}; expected indices in [0, {MAX_BASE_VERTICES})")
    if bad_value.any():
        raise DataError(f"{path}:{linenos[int(np.argmax(bad_value))]}: vertex line has a NaN or "
                        "Inf weight or offset")
    if bad_sum.any():
        k = int(np.argmax(bad_sum))
        raise DataError(f"{path}:{linenos[k]}: vertex line's weights {bary[k].tolist()} sum to "
                        f"{sums[k]:.6g}; expected barycentric weights summing to 1 (within "
                        f"{BARY_SUM_TOL})")


def read_mhclo(path: str | os.PathLike) -> MhcloBinding:
    """Parse a ``.mhclo`` garment binding (see the module docstring for the format).

    Raises:
        DataError: a missing file or a malformed line, named as ``file:line``: a wrong value count,
            a non-numeric or non-finite value, a base-mesh index outside [0, MAX_BASE_VERTICES),
            weights that do not sum to 1, a non-positive scale, a reversed delete range.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as e:
        raise DataError(f"{path}: cannot read the .mhclo file ({e})") from e
    name, obj_file = path.stem, None
    scales = np.full((3, 3), -1.0)
    refs, bary, offs, linenos, delete = [], [], [], [], []
    block = None
    for lineno, raw in enumerate(lines, 1):
        where = f"{path}:{lineno}"
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        words = line.split()
        key = words[0]
        if key == "verts":
            block = "verts"
            continue
        if key == "delete_verts":
            block = "delete"
            delete.extend(_delete_ranges(words[1:], where))
            continue
        if block == "verts" and (key[0].isdigit() or key[0] == "-"):
            if len(words) == 1:
                i = _numbers(words, where, "a single-reference vertex line", int)[0]
                refs.append((i, i, i)), bary.append((1.0, 0.0, 0.0)), offs.append((0.0, 0.0, 0.0))
                linenos.append(lineno)
            elif len(words) == 9:
                idx = _numbers(words[:3], where, "a vertex line's references", int)
                vals = _numbers(words[3:], where, "a vertex line's weights/offsets")
                refs.append(idx), bary.append(vals[:3]), offs.append(vals[3:])
                linenos.append(lineno)
            else:
                raise DataError(f"{where}: vertex line has {len(words)} values; expected 1 (i) or 9 "
                                "(i1 i2 i3 w1 w2 w3 ox oy oz)")
            continue
        if block == "delete" and (key[0].isdigit() or key == "-"):
            delete.extend(_delete_ranges(words, where))
            continue
        block = None  # any other keyword ends a block
        if key in _AXES:
            if len(words) != 4:
                raise DataError(f"{where}: {key} needs 3 values (i j s); found {len(words) - 1}")
            i, j = (_base_index(n, where, key) for n in _numbers(words[1:3], where, key, int))
            s = _numbers(words[3:4], where, key)[0]
            if not 0 < s < float("inf"):
                raise DataError(f"{where}: {key} scale {s} must be positive and finite")
            scales[_AXES[key]] = (i, j, s)
        elif key == "name" and len(words) > 1:
            name = " ".join(words[1:])
        elif key == "obj_file" and len(words) > 1:
            obj_file = " ".join(words[1:])
    if not refs:
        raise DataError(f"{path}: no garment vertices (expected a 'verts 0' block)")
    if obj_file is None:
        raise DataError(f"{path}: no 'obj_file' line naming the garment mesh")
    refs_a = np.asarray(refs, dtype=np.int64)  # (G, 3)
    bary_a, offs_a = np.asarray(bary, dtype=np.float64), np.asarray(offs, dtype=np.float64)
    _check_rows(path, np.asarray(linenos), refs_a, bary_a, offs_a)
    return MhcloBinding(path=path, name=name, obj_path=path.parent / obj_file, refs=refs_a,
                        bary=bary_a, offsets=offs_a, scales=scales,
                        delete_verts=_expand_ranges(delete))


def read_obj_polygons(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and fan-triangulated faces of an ``.obj`` (``v`` and ``f`` lines; ``f a/b/c`` allowed).

    Returns:
        v: (V, 3) float64 vertices in the file's units; faces: (F, 3) int64, 0-based.

    Raises:
        DataError: a missing file, a malformed or non-finite ``v`` line or a malformed ``f`` line
            (``file:line``), or face indices outside the vertices.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as e:
        raise DataError(f"{path}: cannot read the garment mesh ({e})") from e
    verts, v_lines, tris = [], [], []
    for lineno, line in enumerate(lines, 1):
        if line.startswith("v "):
            xyz = line.split()[1:4]
            if len(xyz) != 3:
                raise DataError(f"{path}:{lineno}: 'v' line needs 3 coordinates")
            verts.append(_numbers(xyz, f"{path}:{lineno}", "'v' line"))
            v_lines.append(lineno)
        elif line.startswith("f "):
            idx = _numbers([w.split("/")[0] for w in line.split()[1:]], f"{path}:{lineno}", "'f' line", int)
            if len(idx) < 3:
                raise DataError(f"{path}:{lineno}: face has {len(idx)} vertices; expected at least 3")
            idx = [i - 1 if i > 0 else len(verts) + i for i in idx]  # OBJ: 1-based, negatives relative
            tris.extend((idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1))
    v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    bad = ~np.isfinite(v).all(1)
    if bad.any():
        line = v_lines[int(np.argmax(bad))]
        raise DataError(f"{path}:{line}: 'v' line has a NaN or Inf coordinate")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise DataError(f"{path}: face indices outside the {len(v)} vertices")
    return v, f


def fit_binding(binding: MhcloBinding, base_dm: np.ndarray) -> np.ndarray:
    """Garment vertices from a binding on a base mesh (MakeHuman's proxy fit), in the base's units.

    Args:
        binding: the parsed ``.mhclo``.
        base_dm: (N, 3) float64 hm08 vertices in MakeHuman units (decimetres).

    Returns:
        (G, 3) float64 Σ_k w_k base[i_k] + offset · scale, scale_axis = |base[i]−base[j]|_axis / s.

    Raises:
        DataError: a reference outside the base mesh.
    """
    top = int(max(binding.refs.max(), binding.scales[:, :2].max()))
    if top >= len(base_dm):
        raise DataError(f"{binding.path}: references base vertex {top}; the base mesh has {len(base_dm)}")
    scale = np.ones(3)
    for axis, (i, j, s) in enumerate(binding.scales):
        if s > 0:
            scale[axis] = abs(base_dm[int(i), axis] - base_dm[int(j), axis]) / s
    return np.einsum("gk,gkc->gc", binding.bary, base_dm[binding.refs]) + binding.offsets * scale
