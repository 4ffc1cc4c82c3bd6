"""Shape, dtype and finiteness checks for public entry points, with messages that name the field."""

from __future__ import annotations

import numpy as np
import torch

from fite.errors import NonFiniteError, ShapeError


def _shape_of(x) -> tuple[int, ...]:
    return tuple(x.shape)


def check_shape(
    name: str,
    x,
    spec: str,
    *,
    dims: dict[str, int] | None = None,
    where: str = "",
    kind: str | None = None,
) -> dict[str, int]:
    """Check that ``x`` matches ``spec`` (e.g. ``"B N 3"``; ``*`` any leading dims).

    Named dims bind on first sight and must agree afterwards (pass ``dims`` to share bindings
    across calls). ``kind`` is ``"float"``, ``"int"`` or ``"bool"``. Returns the bindings.

    Raises:
        ShapeError: naming ``where`` (a file), the field and the expected and found shapes.
    """
    dims = {} if dims is None else dims
    tokens = spec.split()
    shape = _shape_of(x)
    prefix = f"{where}: " if where else ""
    expected = f"({', '.join(tokens)})"
    if tokens and tokens[0] == "*":
        tokens = tokens[1:]
        if len(shape) < len(tokens):
            raise ShapeError(
                f"{prefix}field {name!r} has shape {shape}; expected (..., {', '.join(tokens)})"
            )
        shape = shape[len(shape) - len(tokens) :]
    elif len(shape) != len(tokens):
        raise ShapeError(f"{prefix}field {name!r} has shape {_shape_of(x)}; expected {expected}")
    for tok, n in zip(tokens, shape, strict=True):
        if tok.isdigit():
            ok = int(tok) == n
        else:
            ok = dims.setdefault(tok, n) == n
        if not ok:
            raise ShapeError(
                f"{prefix}field {name!r} has shape {_shape_of(x)}; expected {expected} with "
                + ", ".join(f"{k}={v}" for k, v in dims.items())
            )
    if kind is not None:
        dtype = x.dtype
        if isinstance(x, torch.Tensor):
            good = {
                "float": dtype.is_floating_point,
                "int": not dtype.is_floating_point and dtype != torch.bool and not dtype.is_complex,
                "bool": dtype == torch.bool,
            }[kind]
        else:
            good = {
                "float": np.issubdtype(dtype, np.floating),
                "int": np.issubdtype(dtype, np.integer),
                "bool": dtype == np.bool_,
            }[kind]
        if not good:
            raise ShapeError(f"{prefix}field {name!r} has dtype {dtype}; expected {kind}")
    return dims


def check_finite(name: str, x, *, where: str = "") -> None:
    """Raise NonFiniteError if ``x`` holds NaN or Inf."""
    ok = (
        bool(torch.isfinite(x).all()) if isinstance(x, torch.Tensor) else bool(np.isfinite(x).all())
    )
    if not ok:
        prefix = f"{where}: " if where else ""
        raise NonFiniteError(f"{prefix}field {name!r} contains NaN or Inf; expected finite values")
