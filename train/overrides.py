"""`--field.sub=value` command-line overrides over nested typed dataclasses (the one config mechanism).

Values are parsed by the field's annotation: int, float, str, bool (true/false/1/0/yes/no), `X | None`
("none"/"null" -> None), tuple[...] and list[...] (comma-separated; empty string -> empty). After the
overrides, every dataclass is rebuilt so its `__post_init__` validation runs on the final values.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any

from model.configs import config_from_dict

TRUE, FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


class ConfigError(ValueError):
    """A bad override: unknown field, unparsable value or failed validation."""


def _parse(text: str, hint: Any, where: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text.lower() in ("none", "null"):
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return _parse(text, arg, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{where}: cannot parse {text!r} as {hint} ({'; '.join(errors)})")
    if origin in (tuple, list):
        items = [s.strip() for s in text.split(",")] if text.strip() else []
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            args = (args[0],) * len(items)
        elif origin is list:
            args = (args[0] if args else str,) * len(items)
        if len(args) != len(items):
            raise ConfigError(f"{where}: expected {len(args)} comma-separated values, got {text!r}")
        return origin(_parse(s, a, where) for s, a in zip(items, args, strict=True))
    if hint is bool:
        if text.lower() in TRUE:
            return True
        if text.lower() in FALSE:
            return False
        raise ConfigError(f"{where}: {text!r} is not a bool (use true/false)")
    if hint in (int, float, str):
        try:
            return hint(text)
        except ValueError as e:
            raise ConfigError(f"{where}: {text!r} is not a {hint.__name__}") from e
    raise ConfigError(f"{where}: fields of type {hint} cannot be set from the command line")


def _set(obj: Any, path: list[str], text: str, full: str) -> None:
    hints = typing.get_type_hints(type(obj))
    name = path[0]
    names = [f.name for f in dataclasses.fields(obj)]
    if name not in names:
        raise ConfigError(
            f"--{full}: {type(obj).__name__} has no field {name!r} (fields: {', '.join(names)})"
        )
    if len(path) > 1:
        child = getattr(obj, name)
        if not dataclasses.is_dataclass(child):
            raise ConfigError(f"--{full}: {type(obj).__name__}.{name} is not a config section")
        _set(child, path[1:], text, full)
        return
    if dataclasses.is_dataclass(getattr(obj, name)):
        raise ConfigError(f"--{full}: {type(obj).__name__}.{name} is a section; set one of its fields")
    setattr(obj, name, _parse(text, hints[name], f"--{full}"))


def rebuild(obj: Any) -> Any:
    """A fresh copy of a nested dataclass, so every `__post_init__` runs on the current values."""
    values = {}
    for f in dataclasses.fields(obj):
        if not f.init:
            continue
        value = getattr(obj, f.name)
        values[f.name] = rebuild(value) if dataclasses.is_dataclass(value) else value
    try:
        return type(obj)(**values)
    except (ValueError, TypeError, KeyError) as e:
        raise ConfigError(f"invalid {type(obj).__name__}: {e}") from e


def apply_overrides(cfg: Any, argv: list[str]) -> Any:
    """Apply `--a.b=value` (or `--a.b value`) items to a copy of `cfg`; returns the validated copy."""
    cfg = rebuild(cfg)
    i = 0
    while i < len(argv):
        item = argv[i]
        if not item.startswith("--"):
            raise ConfigError(f"unexpected argument {item!r}; overrides look like --field.sub=value")
        key, sep, text = item[2:].partition("=")
        if not sep:
            if i + 1 >= len(argv):
                raise ConfigError(f"--{key}: missing value")
            text, i = argv[i + 1], i + 1
        _set(cfg, key.split("."), text, key)
        i += 1
    return rebuild(cfg)


def to_dict(cfg: Any) -> dict[str, Any]:
    """JSON-friendly nested dict of a dataclass config (tuples become lists)."""
    return dataclasses.asdict(cfg)


def from_dict(cls: type, values: dict[str, Any]) -> Any:
    """Rebuild a nested dataclass from `to_dict` output (model.configs.config_from_dict, which also rebuilds
    the model configs of checkpoints); unknown fields raise ConfigError."""
    try:
        return config_from_dict(cls, values)
    except ValueError as e:
        raise ConfigError(str(e)) from e
