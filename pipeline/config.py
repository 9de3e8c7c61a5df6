"""TOML configuration read into frozen dataclasses and validated at load time.

A configuration class is a frozen dataclass whose fields carry their type and bounds (``bounded``); nested sections
are nested dataclasses. ``build`` turns the mapping read from TOML into an instance and rejects unknown keys, missing
keys, wrong types and out-of-range values with an :class:`~pipeline.errors.InputError` that names the file and the
dotted key. Cross-field rules live in a class's ``problems()`` method, which yields ``(key, problem)`` pairs.

Defaults live in the TOML files under ``configs/``, installed with the package as ``pipeline.configs``
(:func:`defaults_folder`); a file may start from another with ``extends = "other.toml"`` (a path relative to the
file) and change only what differs. A stage's configuration is its defaults, then a user's file, then single keys
(:func:`stage_settings`).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import math
import os
import sys
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

from pipeline.errors import InputError

T = TypeVar("T")

EXTENDS_KEY = "extends"


@functools.cache
def defaults_folder() -> Path:
    """The folder of the configuration defaults shipped with the package: ``configs/`` of the source tree, installed
    as the package data ``pipeline.configs``."""
    return Path(str(importlib.resources.files("pipeline.configs")))


def stage_settings(
    name: str,
    config_file: str | os.PathLike[str] | None = None,
    overrides: Iterable[str] = (),
    settings: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """A stage's configuration as a mapping: the defaults ``configs/<name>.toml``, then ``config_file``, then
    ``overrides`` (``key=value`` strings, the CLI's ``--set``), then ``settings`` (keys given by name, as the
    stage's own options and keyword arguments give them).

    Examples
    --------
    >>> stage_settings("link", settings={"memory": 5}, overrides=["predict=false"])["memory"]
    5
    """
    data = read_toml(defaults_folder() / f"{name}.toml")
    if config_file is not None:
        data = merge(data, read_toml(config_file))
    return merge(merge(data, parse_overrides(overrides)), settings or {})


def bounded(
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    doc: str = "",
) -> Any:
    """A dataclass field with inclusive (``ge``, ``le``) or exclusive (``gt``, ``lt``) numeric bounds.

    The bounds apply to a number or to every element of a tuple of numbers.
    """
    return dataclasses.field(metadata={"gt": gt, "ge": ge, "lt": lt, "le": le, "doc": doc})


def parse_toml(text: str, source: str | os.PathLike[str]) -> dict[str, Any]:
    """Parse TOML text kept in a file (a run file's recorded configuration), naming ``source`` on error."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise InputError(source, f"holds a configuration that is not valid TOML ({error})") from None


def read_toml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a TOML file, resolving ``extends`` chains, and return the merged mapping.

    Raises
    ------
    InputError
        If the file is missing, unreadable, not valid TOML, or extends itself.
    """
    return _read_toml(Path(path), ())


def _read_toml(path: Path, chain: tuple[Path, ...]) -> dict[str, Any]:
    resolved = path.resolve()
    if resolved in chain:
        raise InputError(path, f"'{EXTENDS_KEY}' makes a loop through {resolved.name}")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, "is a folder, not a TOML file") from None
    except UnicodeDecodeError:
        raise InputError(path, "is not a text file") from None
    except tomllib.TOMLDecodeError as error:
        raise InputError(path, f"not valid TOML ({error})") from None
    except OSError as error:
        raise InputError(path, f"cannot be read ({error.strerror})") from None
    base_name = data.pop(EXTENDS_KEY, None)
    if base_name is None:
        return data
    if not isinstance(base_name, str):
        raise InputError(path, f"'{EXTENDS_KEY}' must be a file name in quotes")
    base = _read_toml(path.parent / base_name, (*chain, resolved))
    return merge(base, data)


def merge(base: Mapping[str, Any], overlay: Mapping[str, Any]) -> dict[str, Any]:
    """Deep-merge two mappings: tables merge key by key, any other value in ``overlay`` replaces the base's."""
    merged = dict(base)
    for key, value in overlay.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def parse_overrides(overrides: Iterable[str], source: str = "--set") -> dict[str, Any]:
    """Turn ``key.sub=value`` strings into a nested mapping; values are TOML literals, bare words are strings.

    Examples
    --------
    >>> parse_overrides(["effects.out_of_plane=false", "particles.phi=0.7", "camera.look=gaussian"])
    {'effects': {'out_of_plane': False}, 'particles': {'phi': 0.7}, 'camera': {'look': 'gaussian'}}
    """
    nested: dict[str, Any] = {}
    for text in overrides:
        key, sep, raw = text.partition("=")
        key = key.strip()
        if not sep or not key or any(not part for part in key.split(".")):
            raise InputError(source, f"'{text}' is not of the form key=value")
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()
        node = nested
        parts = key.split(".")
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise InputError(source, f"'{key}' sets a key inside '{part}', which is also given a value")
            node = child
        node[parts[-1]] = value
    return nested


def build(cls: type[T], data: Mapping[str, Any], source: str | os.PathLike[str], prefix: str = "") -> T:
    """Build a configuration dataclass from a mapping, validating every key.

    Parameters
    ----------
    cls
        A dataclass whose fields are plain types (``int``, ``float``, ``bool``, ``str``, ``Literal``, tuples of
        numbers) or nested dataclasses.
    data
        The mapping read from TOML.
    source
        The file the mapping came from, named in every error.
    prefix
        The dotted key of ``data`` inside the whole file (for error messages).

    Raises
    ------
    InputError
        On an unknown key, a missing key, a wrong type, a value out of bounds, or a failed cross-field rule.
    """
    if not isinstance(data, Mapping):
        raise InputError(source, f"'{prefix.rstrip('.')}' must be a table")
    fields = {field.name: field for field in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        known = ", ".join(sorted(fields))
        raise InputError(source, f"unknown key '{prefix}{unknown[0]}' (known here: {known})")
    hints = typing.get_type_hints(cls)
    values: dict[str, Any] = {}
    for name, field in fields.items():
        key = prefix + name
        if name not in data:
            raise InputError(source, f"missing key '{key}'")
        values[name] = _convert(hints[name], data[name], source, key, field.metadata)
    instance = cls(**values)
    check = getattr(instance, "problems", None)
    if check is not None:
        for key, problem in check():
            raise InputError(source, f"'{prefix}{key}': {problem}")
    return instance


def _convert(hint: Any, value: Any, source: str | os.PathLike[str], key: str, meta: Mapping[str, Any]) -> Any:
    if dataclasses.is_dataclass(hint):
        return build(hint, value, source, prefix=key + ".")
    origin = typing.get_origin(hint)
    if origin is Literal:
        choices = typing.get_args(hint)
        if value not in choices:
            raise InputError(source, f"'{key}' must be one of {', '.join(map(repr, choices))}, not {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(hint)
        length = None if (len(args) == 2 and args[1] is Ellipsis) else len(args)
        if not isinstance(value, list) or (length is not None and len(value) != length):
            size = "a list" if length is None else f"a list of {length} values"
            raise InputError(source, f"'{key}' must be {size}, not {value!r}")
        element = args[0]
        return tuple(_convert(element, item, source, key, meta) for item in value)
    if origin in (types.UnionType, typing.Union):
        raise TypeError(f"unsupported configuration type for {key}: {hint}")
    return _scalar(hint, value, source, key, meta)


def _scalar(hint: Any, value: Any, source: str | os.PathLike[str], key: str, meta: Mapping[str, Any]) -> Any:
    if hint is bool:
        if not isinstance(value, bool):
            raise InputError(source, f"'{key}' must be true or false, not {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise InputError(source, f"'{key}' must be a string, not {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(source, f"'{key}' must be a whole number, not {value!r}")
    elif hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(source, f"'{key}' must be a number, not {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise InputError(source, f"'{key}' must be finite, not {value!r}")
    else:
        raise TypeError(f"unsupported configuration type for {key}: {hint}")
    for bound, test, words in (
        ("gt", lambda v, b: v > b, "greater than"),
        ("ge", lambda v, b: v >= b, "at least"),
        ("lt", lambda v, b: v < b, "less than"),
        ("le", lambda v, b: v <= b, "at most"),
    ):
        limit = meta.get(bound)
        if limit is not None and not test(value, limit):
            raise InputError(source, f"'{key}' must be {words} {limit:g}, not {value!r}")
    return value


def to_mapping(config: Any) -> dict[str, Any]:
    """A configuration dataclass as a plain nested mapping (tuples become lists), ready for :func:`to_toml`."""

    def plain(value: Any) -> Any:
        if isinstance(value, Mapping):
            return {key: plain(item) for key, item in value.items()}
        if isinstance(value, (tuple, list)):
            return [plain(item) for item in value]
        return value

    return plain(dataclasses.asdict(config))


def to_toml(data: Mapping[str, Any]) -> str:
    """Write a nested mapping of strings, numbers, booleans and lists of them as TOML text.

    The inverse of ``tomllib.loads`` for the mappings that configurations produce (no dates, no arrays of tables).
    """
    lines: list[str] = []
    _emit_table(data, (), lines)
    return "\n".join(lines).strip() + "\n"


def _emit_table(data: Mapping[str, Any], path: tuple[str, ...], lines: list[str]) -> None:
    scalars = [(k, v) for k, v in data.items() if not isinstance(v, Mapping)]
    tables = [(k, v) for k, v in data.items() if isinstance(v, Mapping)]
    if path and (scalars or not tables):
        lines.append(f"[{'.'.join(_toml_key(p) for p in path)}]")
    for key, value in scalars:
        lines.append(f"{_toml_key(key)} = {_toml_value(value)}")
    if scalars:
        lines.append("")
    for key, value in tables:
        _emit_table(value, (*path, key), lines)


def _toml_key(key: str) -> str:
    if key and all(ch.isalnum() or ch in "_-" for ch in key):
        return key
    return _toml_string(key)


def _toml_string(text: str) -> str:
    escaped = text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t")
    return f'"{escaped}"'


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"TOML has no place for {value!r} here")
        return repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, Sequence):
        return "[" + ", ".join(_toml_value(item) for item in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")
