"""Typed configuration: dataclasses loaded from YAML, strict keys, `key=value` overrides.

Every config section is a dataclass whose defaults live next to the code that uses it. A YAML
file or a dict is turned into the dataclass by `from_dict`, which raises `ConfigError` naming
the full dotted key when a key is unknown, a value has the wrong type, or a number is NaN or
infinite (no key takes one; the dataclass's own range checks run first). Overrides from the
command line (`solver.iterations=10`) are parsed with YAML scalar rules. `save_config` writes
the resolved config next to an output, atomically.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

from sibcl_fg.errors import ConfigError
from sibcl_fg.io import atomic_write_text

T = TypeVar("T")
log = logging.getLogger(__name__)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, key: str) -> Any:
    """Convert a YAML value to the annotated type `tp`, raising ConfigError with `key`."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, key)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(f"{key}: {value!r} fits none of {[_type_name(a) for a in args]}")
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping for {_type_name(tp)}, got {value!r}")
        return from_dict(tp, value, prefix=key)
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{key}: expected one of {list(args)}, got {value!r}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
            return tuple(
                _convert(v, a, f"{key}[{i}]")
                for i, (v, a) in enumerate(zip(value, args, strict=True))
            )
        item_tp = args[0] if args else Any
        items = [_convert(v, item_tp, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):
            # YAML 1.1 reads `2e-4` (no dot) as a string: accept plain numeric strings
            try:
                return float(value)
            except ValueError:
                raise ConfigError(f"{key}: expected a number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if tp is Path:
        if not isinstance(value, (str, Path)):
            raise ConfigError(f"{key}: expected a path, got {value!r}")
        return Path(value)
    return value


def from_dict(cls: type[T], data: dict[str, Any] | None, prefix: str = "") -> T:
    """Build dataclass `cls` from a mapping; unknown keys and wrong types raise ConfigError."""
    data = dict(data or {})
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f" in '{prefix}'" if prefix else ""
        raise ConfigError(f"unknown config key(s){where}: {unknown}; known keys: {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        kwargs[name] = _convert(value, hints[name], key)
    try:
        obj = cls(**kwargs)
    except ConfigError as err:
        if not prefix:
            raise
        raise ConfigError(_prefixed(prefix, str(err))) from err
    for name in kwargs:  # after the config's own checks, which give their own message
        _check_finite(f"{prefix}.{name}" if prefix else name, getattr(obj, name, None))
    return obj


def _check_finite(key: str, value: Any) -> None:
    """Raise ``ConfigError("<key>: must be a finite number, got nan")`` for a NaN or infinite
    float in ``value`` (a number, or lists / tuples of them): no config key takes one."""
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ConfigError(f"{key}: must be a finite number, got {value!r}")
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            _check_finite(f"{key}[{i}]", item)


def _prefixed(prefix: str, msg: str) -> str:
    """``msg`` of a nested config's own check (``"field: ..."`` or ``"<section>.field: ..."``)
    with the full dotted key ``prefix.field``."""
    last = prefix.rsplit(".", 1)[-1]
    if msg.startswith(f"{prefix}."):
        return msg
    if msg.startswith(f"{last}."):
        return f"{prefix}{msg[len(last) :]}"
    return f"{prefix}.{msg}"


def check_range(
    key: str,
    value: float | None,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    none_ok: bool = False,
) -> None:
    """Raise ``ConfigError("<key>: must be ..., got <value>")`` unless ``value`` is finite and
    within the bounds (``None`` passes when ``none_ok``)."""
    if value is None and none_ok:
        return
    bounds = [f"{op} {b:g}" for op, b in ((">=", ge), (">", gt), ("<=", le)) if b is not None]
    want = " and ".join(bounds) + (" (or null)" if none_ok else "")
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: expected a number {want}, got {value!r}") from None
    ok = v == v and abs(v) != float("inf")
    ok = ok and (ge is None or v >= ge) and (gt is None or v > gt) and (le is None or v <= le)
    if not ok:
        raise ConfigError(f"{key}: must be {want}, got {value!r}")


def check_nested_range(cfg: Any, key: str, prefix: str = "", **bounds: Any) -> None:
    """:func:`check_range` of the value at dotted ``key`` inside ``cfg`` (mappings or
    dataclasses, mixed) when it is set there; ``prefix`` starts the key in the message
    (``check_nested_range(cfg.model, "solver.iterations", "model", ge=1)``)."""
    node = cfg
    for part in key.split("."):
        if isinstance(node, dict):
            if part not in node:
                return
            node = node[part]
        elif hasattr(node, part):
            node = getattr(node, part)
        else:
            return
    check_range(f"{prefix}.{key}" if prefix else key, node, **bounds)


def flat_dict(data: Any, prefix: str = "") -> dict[str, Any]:
    """Nested mappings as one level of dotted keys (tuples as lists, so that a config and its
    YAML / JSON round trip compare equal)."""
    if isinstance(data, Mapping):
        out: dict[str, Any] = {}
        for key, value in data.items():
            out.update(flat_dict(value, f"{prefix}.{key}" if prefix else str(key)))
        return out
    return {prefix: list(data) if isinstance(data, tuple) else data}


def changed_keys(
    saved: Any, given: Any, ignore: tuple[str, ...] = (), defaults: Any = None
) -> list[tuple[str, Any, Any]]:
    """``(dotted key, saved value, given value)`` for every key whose value differs between two
    plain configs, sorted; a key is skipped when it or its first part is in ``ignore``; a key
    ``saved`` lacks (a config of an older version) takes its value in ``defaults`` (else
    None)."""
    a, b, d = flat_dict(saved), flat_dict(given), flat_dict(defaults or {})
    out = []
    for key in sorted(set(a) | set(b)):
        if key in ignore or key.split(".")[0] in ignore:
            continue
        was, now = a.get(key, d.get(key)), b.get(key)
        if was != now:
            out.append((key, was, now))
    return out


def to_dict(cfg: Any) -> Any:
    """Plain-data view of a config (paths as strings, tuples as lists) for YAML/JSON."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_dict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, dict):
        return {k: to_dict(v) for k, v in cfg.items()}
    if isinstance(cfg, Path):
        return str(cfg)
    return cfg


def parse_overrides(overrides: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """Turn `["a.b=1", "c=[1, 2]"]` into a nested dict, values parsed as YAML scalars."""
    nested: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected key=value")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not key:
            raise ConfigError(f"override {item!r}: empty key")
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError as err:
            raise ConfigError(
                f"override {item!r}: value is not valid YAML ({_problem(err)})"
            ) from err
        node = nested
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: '{part}' is not a section")
        node[parts[-1]] = value
    return nested


def deep_merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    """Recursively merge `update` into a copy of `base`."""
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _problem(err: yaml.YAMLError) -> str:
    """A YAML error in one line: the problem and where (PyYAML's own text spans several lines,
    quoting the document)."""
    problem = getattr(err, "problem", None) or (str(err).splitlines() or ["unknown error"])[0]
    mark = getattr(err, "problem_mark", None)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    return f"{problem}{where}"


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (a YAML config expected)") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read the config ({err.strerror or err})") from err
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML ({_problem(err)})") from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def load_config(
    cls: type[T], path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()
) -> T:
    """Defaults of `cls`, updated by the YAML file at `path`, updated by `key=value` overrides."""
    data: dict[str, Any] = {}
    if path is not None:
        data = load_yaml(path)
    data = deep_merge(data, parse_overrides(list(overrides)))
    try:
        return from_dict(cls, data)
    except ConfigError as err:
        where = f"{path}: " if path is not None else ""
        raise ConfigError(f"{where}{err}") from err


def save_config(cfg: Any, out_dir: str | Path, name: str = "config.yaml") -> Path:
    """Write the resolved config as YAML into `out_dir` (atomically)."""
    text = yaml.safe_dump(to_dict(cfg), sort_keys=False)
    return atomic_write_text(Path(out_dir) / name, text, clean_stale=True)
