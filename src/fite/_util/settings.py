"""One reader for settings: YAML files and ``--set a.b=value`` overrides onto frozen dataclasses.

Every stage's config is a frozen dataclass; this module turns plain data (YAML, or the text of
``--set``) into such a dataclass without silent coercion (2.7 is not an int, ``5`` is not a bool),
with the nearest field name suggested for a typo. Booleans read as text accept
``true/yes/1/on`` and ``false/no/0/off``, whatever the stage.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from fite.errors import ConfigError

__all__ = ["replace_from", "parse_sets", "read_yaml_mapping", "to_plain", "field_names"]

T = TypeVar("T")

_TRUE, _FALSE = ("true", "yes", "1", "on"), ("false", "no", "0", "off")
_NONE = ("none", "null", "~", "")


def field_names(cls_or_obj) -> list[str]:
    """The dataclass's field names, in order."""
    return [f.name for f in dataclasses.fields(cls_or_obj)]


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _describe(tp) -> str:
    if tp is bool:
        return "true or false"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a finite number"
    if tp is str:
        return "text"
    origin = typing.get_origin(tp)
    if origin is tuple:
        return "a list (YAML) or comma-separated values (--set)"
    if origin is dict:
        return "a mapping"
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return " or ".join(_describe(a) for a in args) + " or none"
    return getattr(tp, "__name__", str(tp))


def _coerce(tp, value, bad: ConfigError):
    """``value`` as type ``tp``: text (from ``--set``) is parsed, typed values (YAML) are checked."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None or (isinstance(value, str) and value.strip().lower() in _NONE):
            return None
        for a in args:
            try:
                return _coerce(a, value, bad)
            except ConfigError:
                continue
        raise bad
    if origin is tuple:
        args = typing.get_args(tp)
        items = [v.strip() for v in value.split(",") if v.strip()] if isinstance(value, str) else value
        if not isinstance(items, (list, tuple)):
            raise bad
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, bad) for v in items)
        if len(items) != len(args):
            raise bad
        return tuple(_coerce(a, v, bad) for a, v in zip(args, items, strict=True))
    if origin is dict:
        key_type, value_type = typing.get_args(tp)
        if not isinstance(value, Mapping):
            raise bad
        return {_coerce(key_type, k, bad): _coerce(value_type, v, bad) for k, v in value.items()}
    if isinstance(value, str) and tp is not str:
        text = value.strip().lower()
        if tp is bool:
            if text not in _TRUE + _FALSE:
                raise bad
            return text in _TRUE
        try:
            value = int(text) if tp is int else float(text)
        except ValueError:
            raise bad from None
    if tp is bool:
        if not isinstance(value, bool):
            raise bad
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise bad
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise bad
        return value
    raise bad


def _nearest(key: str, names: Sequence[str]) -> str:
    close = difflib.get_close_matches(key, list(names), n=1)
    return f"; did you mean {close[0]!r}?" if close else f"; expected one of {', '.join(names)}"


def replace_from(base: T, data: Mapping, *, where: str = "config", prefix: str = "") -> T:
    """``base`` with the fields named in ``data`` replaced (nested dataclasses by nested mappings).

    Raises ConfigError naming ``where``, the key (``prefix`` + name) and what was expected."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: {prefix.rstrip('.') or 'settings'}: expected a mapping (key: value), "
                          f"got {type(data).__name__}")
    hints, names = _hints(type(base)), field_names(base)
    changes = {}
    for key, value in data.items():
        if not isinstance(key, str) or key not in names:
            raise ConfigError(f"{where}: unknown key {prefix}{key!r}{_nearest(str(key), names)}")
        tp, current = hints[key], getattr(base, key)
        if dataclasses.is_dataclass(current):
            changes[key] = replace_from(current, value, where=where, prefix=f"{prefix}{key}.")
            continue
        shown = f"{prefix}{key}"
        bad = ConfigError(f"{where}: key {shown!r} is {value!r}; expected {_describe(tp)}")
        changes[key] = _coerce(tp, value, bad)
    return dataclasses.replace(base, **changes)


def parse_sets(items: Sequence[str] | None, *, where: str = "--set") -> dict:
    """``["a.b=1", "c=x"]`` → ``{"a": {"b": "1"}, "c": "x"}`` (values stay text; types come later)."""
    out: dict = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key or any(not part for part in key.split(".")):
            raise ConfigError(f"{where} {item!r}: expected KEY=VALUE (KEY may be dotted, e.g. avatar.epochs=10)")
        node = out
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{where} {item!r}: {part!r} is set to a value and used as a section")
        if isinstance(node.get(leaf), dict):
            raise ConfigError(f"{where} {item!r}: {key!r} is a section, not a setting")
        node[leaf] = value.strip()
    return out


def read_yaml_mapping(path: str | os.PathLike, what: str) -> dict:
    """The mapping a YAML file holds; a missing file, bad YAML or a non-mapping is a ConfigError."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: file not found; expected a YAML file of {what}")
    try:
        blob = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: not valid YAML ({' '.join(str(e).split())})") from e
    if blob is None:
        return {}
    if not isinstance(blob, dict):
        raise ConfigError(f"{path}: expected a mapping of {what} (key: value), got {type(blob).__name__}")
    return blob


def to_plain(obj):
    """Plain data (dataclasses as dicts, tuples as lists) for YAML and JSON records."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    return obj
