"""Read user-supplied SMPL / SMPL-H / SMPL-X model files and turn them into a SkinnedBody (method §1.1).

This module owns the model-file formats: the Python-2 ``.pkl`` releases (read with a restricted
unpickler that builds only numpy arrays, scipy sparse matrices and inert stand-ins for chumpy
objects, so neither chumpy nor smplx is needed and no other code can run) and the ``.npz``
releases (read without pickle). Joints come from ``J_regressor`` applied to the rest mesh, which
is either the template shaped by ``betas`` or a subject's minimal T-pose mesh with betas forced to
zero, as FITE does (method §1.1). The SMPL rest pose is a T-pose, so ``tpose`` is zero.
"""

from __future__ import annotations

import importlib
import io
import json
import math
import os
import pickle
import pickletools
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fite._util.io import load_npz
from fite.body.skinned_body import SMPL_JOINT_NAMES, SkinnedBody
from fite.errors import BodyModelError, FiteError

WEIGHT_RENORM_TOL = 1e-3  # rows off by less than this are float round-off and get renormalised
NEGATIVE_WEIGHT_TOL = 1e-6  # tiny negative weights from float export are clipped to 0
KIND_BY_JOINTS = {24: "smpl", 52: "smplh", 55: "smplx"}
_FINGERS = tuple(f"{f}{i}" for f in ("index", "middle", "pinky", "ring", "thumb") for i in (1, 2, 3))
_HANDS = tuple(f"{s}_{f}" for s in ("left", "right") for f in _FINGERS)
JOINT_NAMES = {
    "smpl": SMPL_JOINT_NAMES,
    "smplh": SMPL_JOINT_NAMES[:22] + _HANDS,
    "smplx": SMPL_JOINT_NAMES[:22] + ("jaw", "left_eye_smplhf", "right_eye_smplhf") + _HANDS,
}
_REQUIRED = ("v_template", "shapedirs", "J_regressor", "weights", "kintree_table", "f")
MAX_CHUMPY_DEPTH = 32  # chumpy expressions in model files nest a few levels; deeper ones are hostile
MIN_DENSE_BUDGET = 1 << 20  # elements a sparse matrix may expand to, at least (small test files)


@dataclass(frozen=True)
class SmplModel:
    """The arrays of an SMPL-family model file, in the model's rest (T-pose) frame, metres.

    Attributes:
        v_template: (V, 3) float64 mean-shape rest vertices.
        shapedirs: (V, 3, S) float64 shape blend shapes (SMPL-X: shape then expression dims).
        posedirs: (V, 3, P) float64 pose blend shapes, or None when the file has none.
        J_regressor: (J, V) float64 dense joint regressor.
        weights: (V, J) float64 skinning weights, rows summing to 1.
        parents: (J,) int64 parent per joint, −1 for the root; parents precede children.
        faces: (F, 3) int64 triangle indices.
        kind: "smpl", "smplh" or "smplx", from the joint count.
        path: the file it was read from.
    """

    v_template: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray | None
    J_regressor: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    faces: np.ndarray
    kind: str
    path: str

    @property
    def num_betas(self) -> int:
        return int(self.shapedirs.shape[2])

    @property
    def gender(self) -> str | None:
        """"female", "male" or "neutral" when the file name says so, else None."""
        return _gender_from_name(Path(self.path).name)


# --------------------------------------------------------------------------- restricted unpickling
class _Stub:
    """Inert stand-in for a pickled chumpy object or scipy csc/csr matrix; BUILD only stores state.

    ``named`` is the class the file named, e.g. ``"chumpy.ch.Ch"`` or ``"scipy.sparse.csc.csc_matrix"``.
    """

    named = ""

    def __setstate__(self, state) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict state, slot state)
            state = {**(state[0] or {}), **(state[1] or {})}
        self.state = state if isinstance(state, dict) else {}


def _numpy_attr(module: str, name: str):
    for mod in (module.replace("numpy.core", "numpy._core"), module):  # numpy 2 renamed numpy.core
        try:
            return getattr(importlib.import_module(mod), name)
        except (ImportError, AttributeError):
            continue
    raise pickle.UnpicklingError(f"numpy has no {module}.{name}")


def _latin1_encode(text: str, encoding: str = "utf-8") -> bytes:
    # Python 3 protocol-2 pickles store bytes as _codecs.encode(text, "latin1").
    if encoding.lower().replace("-", "") not in ("latin1", "utf8"):
        raise pickle.UnpicklingError(f"refuses encoding {encoding!r}")
    return text.encode(encoding)


def _check_dtype(dtype) -> None:
    """Refuse a dtype whose unpickled flags differ from a fresh one's, or that is not plain.

    numpy trusts a dtype's flags: an "object items" flag set on float64 makes it treat the numbers
    as object pointers (errors or crashes), so only plain numbers and strings pass.
    """
    if (
        not isinstance(dtype, np.dtype)
        or dtype.kind not in "biufUS"
        or dtype.fields is not None
        or dtype.flags != np.dtype(dtype.str).flags
    ):
        raise pickle.UnpicklingError(f"refuses array dtype {dtype!r}")


class _CheckedArray(np.ndarray):
    """The array a numpy pickle rebuilds, with its dtype checked before numpy takes its data."""

    def __setstate__(self, state) -> None:
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise pickle.UnpicklingError("refuses an array state that is not numpy's")
        _check_dtype(state[-3])  # (version,) shape, dtype, is_fortran, data
        super().__setstate__(state)


def _checked_numpy(module: str, name: str):
    """numpy's ``_reconstruct``, ``scalar`` or ``_frombuffer``, with shape and dtype checks.

    numpy pickles an array as ``_reconstruct(ndarray, (0,), b"b")`` and then sets its state; a
    non-empty shape would allocate memory the file does not hold.
    """
    func = _numpy_attr(module, name)

    def reconstruct(subtype, shape, dtype):
        if subtype is not np.ndarray or not isinstance(shape, tuple) or math.prod(shape) != 0:
            raise pickle.UnpicklingError(f"refuses {module}.{name} of shape {shape!r}")
        return func(_CheckedArray, shape, dtype)

    def with_dtype(*args):  # scalar(dtype, data) and _frombuffer(buf, dtype, shape, order)
        _check_dtype(args[0] if name == "scalar" else args[1])
        return func(*args)

    return reconstruct if name == "_reconstruct" else with_dtype


def _reconstructor(cls, base, state):
    # copy_reg._reconstructor for protocol 0/1 objects, limited to our stubs on a plain object base.
    if base is not object or not issubclass(cls, _Stub):
        raise pickle.UnpicklingError(f"refuses to reconstruct {cls!r} on base {base!r}")
    return object.__new__(cls)


_NUMPY_NAMES = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
}
_SAFE_BUILTINS = {"object": object, "set": set, "frozenset": frozenset}
_SPARSE_MODULES = {"scipy.sparse.csc", "scipy.sparse._csc", "scipy.sparse.csr", "scipy.sparse._csr",
                   "scipy.sparse", "scipy.sparse._arrays"}
_SPARSE_NAMES = {"csc_matrix", "csr_matrix", "csc_array", "csr_array"}


class _SmplUnpickler(pickle.Unpickler):
    """Unpickler that resolves only the classes an SMPL-family model file legitimately names."""

    def __init__(self, file, path: str) -> None:
        super().__init__(file, encoding="latin1")
        self._path = path
        self._stubs: dict[tuple[str, str], type] = {}

    def _stub(self, module: str, name: str) -> type:
        """One stand-in subclass per named class, remembering which class the file named."""
        if (module, name) not in self._stubs:
            self._stubs[module, name] = type(f"_Stub_{name}", (_Stub,), {"named": f"{module}.{name}"})
        return self._stubs[module, name]

    def find_class(self, module: str, name: str):
        if (module, name) in _NUMPY_NAMES:
            return _checked_numpy(module, name)
        if module == "numpy" and name in ("ndarray", "dtype"):
            return getattr(np, name)
        if module == "_codecs" and name == "encode":
            return _latin1_encode
        if module in ("copy_reg", "copyreg") and name == "_reconstructor":
            return _reconstructor
        if module in ("__builtin__", "builtins") and name in _SAFE_BUILTINS:
            return _SAFE_BUILTINS[name]
        if module in _SPARSE_MODULES and name in _SPARSE_NAMES:
            return self._stub(module, name)
        if (module == "chumpy" or module.startswith("chumpy.")) and name.isidentifier():
            return self._stub(module, name)
        raise BodyModelError(
            f"{self._path}: refuses to unpickle class '{module}.{name}'; "
            "SMPL-family files contain only arrays"
        )


_CH_BINARY = {"add": np.add, "subtract": np.subtract, "multiply": np.multiply, "divide": np.divide}


def _to_array(obj, path: str, key: str, budget: int, depth: int = 0):
    """Turn a chumpy stand-in or sparse stand-in into a numpy array; other values pass through.

    ``budget`` bounds the elements a sparse matrix may expand to or a chumpy operation may
    produce (the file's size), so a small file cannot claim gigabytes.
    """
    if isinstance(obj, np.ndarray):
        return np.asarray(obj)  # a plain ndarray view of a _CheckedArray
    if not isinstance(obj, _Stub):
        return obj
    if depth > MAX_CHUMPY_DEPTH:
        raise BodyModelError(
            f"{path}: field {key!r} nests chumpy objects deeper than {MAX_CHUMPY_DEPTH} levels"
        )
    s, name = obj.state, obj.named.rsplit(".", 1)[-1]
    if obj.named.startswith("scipy."):
        return _sparse_to_dense(s, name, path, key, budget)
    try:
        if "x" in s:  # a Ch leaf holds its value in x
            return np.asarray(_to_array(s["x"], path, key, budget, depth + 1))
        a = np.asarray(_to_array(s["a"], path, key, budget, depth + 1))
        if name in _CH_BINARY and "b" in s:
            b = np.asarray(_to_array(s["b"], path, key, budget, depth + 1))
            if a.dtype.kind not in "biuf" or b.dtype.kind not in "biuf":
                raise TypeError(f"operands of dtype {a.dtype} and {b.dtype}; expected numbers")
            if math.prod(np.broadcast_shapes(a.shape, b.shape)) > max(a.size + b.size, budget):
                raise ValueError(f"operands of shape {a.shape} and {b.shape} broadcast too far")
            with np.errstate(all="ignore"):  # inf or NaN results are refused as non-finite later
                return _CH_BINARY[name](a, b)
        if name == "Select" and "idxs" in s:
            out = a.ravel()[np.asarray(s["idxs"], dtype=np.int64)]
            shape = s.get("preferred_shape")
            return out if shape is None else out.reshape(tuple(shape))
        return a
    except (KeyError, TypeError, ValueError, IndexError, OverflowError) as e:
        raise BodyModelError(
            f"{path}: field {key!r} is a chumpy {obj.named} object without a readable array "
            f"({type(e).__name__}: {e})"
        ) from e


def _sparse_to_dense(s: dict, name: str, path: str, key: str, budget: int) -> np.ndarray:
    """A pickled scipy csc/csr matrix's state as a dense array of at most ``budget`` elements."""
    import scipy.sparse as sp

    try:
        shape = tuple(int(n) for n in s.get("_shape", s.get("shape")))
        if len(shape) != 2 or min(shape) < 0 or math.prod(shape) > budget:
            raise ValueError(f"shape {shape} is not a matrix of at most {budget} elements")
        cls = sp.csc_matrix if name.startswith("csc") else sp.csr_matrix
        m = cls((s["data"], s["indices"], s["indptr"]), shape=shape)
        m.check_format(full_check=True)  # toarray trusts indices and indptr: out of range crashes
        return m.toarray()
    except (KeyError, TypeError, ValueError, IndexError, OverflowError) as e:
        raise BodyModelError(f"{path}: field {key!r} is an unreadable sparse matrix ({e})") from e


_OPCODES = {op.code.encode("latin1"): op for op in pickletools.opcodes}
_LENGTH_BYTES = {  # (bytes, signed) of the length before a variable-size opcode argument
    pickletools.TAKEN_FROM_ARGUMENT1: (1, False), pickletools.TAKEN_FROM_ARGUMENT4: (4, True),
    pickletools.TAKEN_FROM_ARGUMENT4U: (4, False), pickletools.TAKEN_FROM_ARGUMENT8U: (8, False),
}


def _check_lengths(raw: bytes) -> None:
    """Walk the opcodes (building nothing) and refuse one whose argument runs past the file's end.

    The unpickler allocates the length a bytes opcode claims before it reads the bytes, so a small
    file claiming 2 GB would allocate 2 GB; this walk skips arguments without decoding them.
    """
    pos, end = 0, len(raw)
    while pos < end:
        op = _OPCODES.get(raw[pos : pos + 1])
        if op is None:
            raise pickle.UnpicklingError(f"unknown opcode {raw[pos:pos + 1]!r} at byte {pos}")
        pos += 1
        if op.name == "STOP":
            return
        n = op.arg.n if op.arg is not None else 0
        if n >= 0:
            pos += n
        elif n == pickletools.UP_TO_NEWLINE:  # GLOBAL and INST take two lines (module, name)
            for _ in range(2 if op.arg.name == "stringnl_noescape_pair" else 1):
                pos = raw.index(b"\n", pos) + 1
        else:
            width, signed = _LENGTH_BYTES[n]
            size = int.from_bytes(raw[pos : pos + width], "little", signed=signed)
            pos += width + max(size, 0)
        if pos > end:
            raise pickle.UnpicklingError(
                f"{op.name} claims more bytes than the {end}-byte file holds"
            )


def read_safe_pickle(path: str | os.PathLike) -> dict:
    """Read a dict-of-arrays pickle (SMPL models, SMPL-X parameter files) with the restricted unpickler.

    Only numpy arrays, scipy sparse matrices and inert chumpy stand-ins are built; any other class is
    refused with a BodyModelError naming the file and the class, and no code from the file runs.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
        _check_lengths(raw)
        data = _SmplUnpickler(io.BytesIO(raw), str(path)).load()
    except FiteError:
        raise
    except Exception as e:  # a corrupt or hostile pickle can raise almost anything
        reason = " ".join(str(e).split())  # one line, whatever the unpickler's message holds
        raise BodyModelError(f"{path}: not a readable SMPL-family pickle ({type(e).__name__}: {reason})") from e
    if not isinstance(data, dict):
        raise BodyModelError(f"{path}: holds a {type(data).__name__}; expected a dict of model arrays")
    bad = [k for k in data if not isinstance(k, (str, bytes))]
    if bad:
        raise BodyModelError(
            f"{path}: has a key of type {type(bad[0]).__name__}; expected text keys"
        )
    budget = max(len(raw), MIN_DENSE_BUDGET)
    keys = [k.decode("latin1") if isinstance(k, bytes) else k for k in data]
    return {k: _to_array(v, str(path), k, budget) for k, v in zip(keys, data.values(), strict=True)}


# --------------------------------------------------------------------------- validation
def _numeric(path: str, key: str, value, dtype) -> np.ndarray:
    try:
        arr = np.asarray(value)
        if arr.dtype.kind not in "biuf":  # complex, strings, objects, dates
            raise TypeError(f"dtype {arr.dtype}")
        if np.issubdtype(dtype, np.integer) and arr.dtype.kind == "f":
            if not ((np.abs(arr) < 2**53) & (arr == np.round(arr))).all():  # NaN fails too
                raise TypeError(f"dtype {arr.dtype} with non-integer values; expected indices")
        arr = arr.astype(dtype)
    except (TypeError, ValueError) as e:
        raise BodyModelError(f"{path}: field {key!r} is not a numeric array ({e})") from e
    if np.issubdtype(dtype, np.floating) and not np.isfinite(arr).all():
        raise BodyModelError(f"{path}: field {key!r} contains NaN or Inf; expected finite values")
    return arr


def _expect(path: str, key: str, arr: np.ndarray, spec: str, dims: dict[str, int]) -> None:
    tokens = spec.split()
    ok = arr.ndim == len(tokens)
    if ok:
        for tok, n in zip(tokens, arr.shape, strict=True):
            ok = ok and (int(tok) == n if tok.isdigit() else dims.setdefault(tok, n) == n)
    if not ok:
        known = [f"{t}={dims[t]}" for t in tokens if not t.isdigit() and t in dims]
        tail = f" with {', '.join(known)}" if known else ""
        raise BodyModelError(
            f"{path}: field {key!r} has shape {tuple(arr.shape)}; expected ({', '.join(tokens)}){tail}"
        )


def _parents_from_kintree(path: str, kintree: np.ndarray) -> np.ndarray:
    J = kintree.shape[1]
    if not np.array_equal(kintree[1], np.arange(J)):
        raise BodyModelError(f"{path}: field 'kintree_table' row 1 must list joints 0..{J - 1} in order")
    parents = kintree[0].astype(np.int64)
    if parents[0] < 0 or parents[0] >= J:  # root parent is -1 or a uint32 sentinel (4294967295)
        parents[0] = -1
    bad = [j for j in range(1, J) if not 0 <= parents[j] < j]
    if parents[0] != -1 or bad:
        raise BodyModelError(
            f"{path}: field 'kintree_table' must give joint 0 no parent and each other joint a parent "
            f"that precedes it; joints {bad} do not"
        )
    return parents


def _normalise_weights(path: str, w: np.ndarray) -> np.ndarray:
    if w.min() < -NEGATIVE_WEIGHT_TOL:
        raise BodyModelError(f"{path}: field 'weights' has negative entries (min {w.min():.3g})")
    w = np.clip(w, 0.0, None)
    sums = w.sum(axis=1)
    err = float(np.abs(sums - 1.0).max()) if len(sums) else 0.0
    if err > WEIGHT_RENORM_TOL:
        worst = int(np.abs(sums - 1.0).argmax())
        raise BodyModelError(
            f"{path}: field 'weights' rows must sum to 1; row {worst} sums to {sums[worst]:.6g}"
        )
    return w / sums[:, None]


def read_smpl_model(path: str | os.PathLike) -> SmplModel:
    """Read an SMPL, SMPL-H or SMPL-X model file (``.pkl`` or ``.npz``) without chumpy or smplx.

    Args:
        path: the model file, e.g. ``SMPL_FEMALE.pkl`` or ``SMPLX_NEUTRAL.npz``.

    Returns:
        The validated model arrays; the kind is detected from the joint count (24, 52 or 55).

    Raises:
        BodyModelError: naming the file (and field) when it is missing, unreadable, names any class
            other than arrays, sparse matrices and chumpy objects, lacks a key, has a wrong shape,
            holds NaN, or has a bad kinematic tree or weight rows that do not sum to 1.
    """
    p = Path(path)
    where = str(p)
    if not p.is_file():
        raise BodyModelError(f"{where}: model file not found")
    suffix = p.suffix.lower()
    if suffix == ".pkl":
        raw = read_safe_pickle(p)
    elif suffix == ".npz":
        raw = load_npz(p, _REQUIRED + ("posedirs", "faces"), error=BodyModelError)
    else:
        raise BodyModelError(f"{where}: unknown model file type {suffix!r}; expected .pkl or .npz")
    if "f" not in raw and "faces" in raw:
        raw["f"] = raw["faces"]
    missing = [k for k in _REQUIRED if k not in raw]
    if missing:
        raise BodyModelError(
            f"{where}: missing field(s) {', '.join(missing)}; an SMPL model file needs {', '.join(_REQUIRED)}"
        )
    v = _numeric(where, "v_template", raw["v_template"], np.float64)
    kintree = _numeric(where, "kintree_table", raw["kintree_table"], np.int64)
    dims: dict[str, int] = {}
    _expect(where, "v_template", v, "V 3", dims)
    if dims["V"] == 0:
        raise BodyModelError(f"{where}: field 'v_template' is empty; expected (V, 3) with V >= 1")
    _expect(where, "kintree_table", kintree, "2 J", dims)
    J = dims["J"]
    if J not in KIND_BY_JOINTS:
        raise BodyModelError(
            f"{where}: field 'kintree_table' has {J} joints; expected 24 (SMPL), 52 (SMPL-H) or 55 (SMPL-X)"
        )
    parents = _parents_from_kintree(where, kintree)
    arrays = {}
    for key, spec, dtype in (("shapedirs", "V 3 S", np.float64), ("J_regressor", "J V", np.float64),
                             ("weights", "V J", np.float64), ("f", "F 3", np.int64)):
        arrays[key] = _numeric(where, key, raw[key], dtype)
        _expect(where, key, arrays[key], spec, dims)
    posedirs = None
    if raw.get("posedirs") is not None:
        posedirs = _numeric(where, "posedirs", raw["posedirs"], np.float64)
        _expect(where, "posedirs", posedirs, "V 3 P", dims)
    faces = arrays["f"]
    if faces.size and (faces.min() < 0 or faces.max() >= dims["V"]):
        raise BodyModelError(f"{where}: field 'f' indexes outside [0, {dims['V']})")
    return SmplModel(
        v_template=v, shapedirs=arrays["shapedirs"], posedirs=posedirs,
        J_regressor=arrays["J_regressor"], weights=_normalise_weights(where, arrays["weights"]),
        parents=parents, faces=faces, kind=KIND_BY_JOINTS[J], path=where,
    )


# --------------------------------------------------------------------------- bodies
def _gender_from_name(name: str) -> str | None:
    low = name.lower()
    for gender in ("female", "male", "neutral"):  # "female" first: it contains "male"
        if gender in low:
            return gender
    m = re.match(r"basicmodel_([fmn])_", low)  # SMPL v1.0 names: basicModel_f_lbs_10_207_0_v1.0.0
    return {"f": "female", "m": "male", "n": "neutral"}[m.group(1)] if m else None


def _rest_vertices(model: SmplModel, betas, tpose_vertices) -> tuple[np.ndarray, list | None]:
    """(V, 3) rest vertices from a T-pose mesh or from betas, and the betas as a list (or None)."""
    beta_list = None
    if betas is not None:
        b = np.asarray(betas, dtype=np.float64).reshape(-1)
        if not np.isfinite(b).all():
            raise BodyModelError(f"{model.path}: betas contain NaN or Inf")
        if b.size > model.num_betas:
            raise BodyModelError(
                f"{model.path}: got {b.size} betas; the model has only {model.num_betas} shape dims"
            )
        if tpose_vertices is not None and np.any(b != 0):
            raise BodyModelError(  # method §1.1: a minimal mesh already carries the shape
                f"{model.path}: betas must be zero (or omitted) when a minimal T-pose mesh is given"
            )
        beta_list = b.tolist()
    if tpose_vertices is None:
        b = np.asarray(beta_list or [], dtype=np.float64)
        return model.v_template + model.shapedirs[:, :, : b.size] @ b, beta_list  # (V, 3)
    V = model.v_template.shape[0]
    v = np.asarray(tpose_vertices, dtype=np.float64)
    if v.shape != (V, 3):
        raise BodyModelError(
            f"{model.path}: the T-pose mesh has shape {tuple(v.shape)}; expected ({V}, 3) "
            f"to match the {model.kind} model's vertices"
        )
    if not np.isfinite(v).all():
        raise BodyModelError(f"{model.path}: the T-pose mesh contains NaN or Inf")
    return v, beta_list


def body_from_smpl(
    model: SmplModel,
    *,
    betas: Sequence[float] | np.ndarray | None = None,
    tpose_vertices: np.ndarray | None = None,
) -> SkinnedBody:
    """Build a SkinnedBody from a model and either shape parameters or a minimal T-pose mesh.

    With ``tpose_vertices`` (FITE's ``minimal_tpose.ply``, CAPE's ``minimal_body_shape``) the mesh
    replaces the template and betas are zero (method §1.1); otherwise
    ``v = v_template + shapedirs[..., :len(betas)] @ betas`` (mean shape when betas is None).
    Joints are ``J_regressor @ v`` in both cases. Pose blend shapes are not applied.

    Args:
        model: a model from :func:`read_smpl_model`.
        betas: (S',) shape parameters, S' <= model.num_betas.
        tpose_vertices: (V, 3) float minimal-body vertices in the model's T-pose, metres.

    Returns:
        The body, float64, with zero ``tpose`` (the SMPL rest pose is a T-pose).

    Raises:
        BodyModelError: too many betas, non-zero betas together with a mesh, a mesh whose vertex
            count differs from the model's, or non-finite input.
    """
    v, beta_list = _rest_vertices(model, betas, tpose_vertices)
    joints = model.J_regressor @ v  # (J, 3)
    J = joints.shape[0]
    source = {
        "model": model.kind, "file": Path(model.path).name, "gender": model.gender,
        "betas": None if tpose_vertices is not None else (beta_list or []),
        "tpose_mesh": tpose_vertices is not None,
    }
    body = SkinnedBody(  # torch.tensor copies, so the body shares no memory with the model
        vertices=torch.tensor(v, dtype=torch.float64),
        faces=torch.tensor(model.faces, dtype=torch.int64),
        weights=torch.tensor(model.weights, dtype=torch.float64),
        joints=torch.tensor(joints, dtype=torch.float64),
        parents=torch.tensor(model.parents, dtype=torch.int64),
        joint_names=JOINT_NAMES[model.kind],
        tpose=torch.zeros(J, 3, dtype=torch.float64),
        source=json.dumps(source),
    )
    try:
        return body.validate(where=model.path)
    except FiteError as e:
        raise BodyModelError(str(e)) from e


def load_smpl_body(
    path: str | os.PathLike,
    *,
    betas: Sequence[float] | None = None,
    tpose_vertices: np.ndarray | None = None,
) -> SkinnedBody:
    """Read a model file and build its body; see :func:`read_smpl_model` and :func:`body_from_smpl`."""
    return body_from_smpl(read_smpl_model(path), betas=betas, tpose_vertices=tpose_vertices)
