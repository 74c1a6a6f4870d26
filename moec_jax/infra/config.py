"""The one override mechanism for every configuration: frozen (nested) dataclasses and dotted
``key=value`` strings.

``apply_overrides(cfg, ["trials=3", "adapt.moec.tau=0.2", "adapt.failure.budget=mine:800"])`` walks
the nested dataclasses by the dotted key, converts the string to the field's type hint and rebuilds
the path with :func:`dataclasses.replace` (so each dataclass's ``__post_init__`` validates it).
Unknown keys fail with the closest valid names, a key given twice fails, and a value that does not
convert names the key, the value and the type it wanted.  :func:`to_dict` / :func:`from_dict` round-trip
a config through JSON (a run's ``config.json``).

Converted types: ``int``, ``float``, ``bool`` (true/false/1/0/yes/no/on/off), ``str``,
``tuple[X, ...]`` (comma-separated; empty string = empty tuple), ``Mapping[str, int]`` (``k:v,k:v``
updates those keys; a bare number sets every key), ``Optional[X]`` (``none`` = None) and nested
dataclasses (only through their own dotted keys).
"""
from __future__ import annotations

import dataclasses
import difflib
import typing
from collections.abc import Mapping as AbcMapping
from typing import Any, Iterable, Mapping

_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


class ConfigError(ValueError):
    """A bad override or config file: names the key, the value and what is allowed."""


def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def keys(cfg_or_cls, prefix: str = "") -> list[str]:
    """Every dotted key of a (nested) config dataclass, in field order."""
    cls = cfg_or_cls if isinstance(cfg_or_cls, type) else type(cfg_or_cls)
    hints = _hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        h = hints[f.name]
        if dataclasses.is_dataclass(h):
            out += keys(h, f"{prefix}{f.name}.")
        else:
            out.append(prefix + f.name)
    return out


def _unknown(key: str, valid: list[str], where: str) -> ConfigError:
    close = difflib.get_close_matches(key, valid, n=3, cutoff=0.5)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    return ConfigError(f"unknown {where} key {key!r}{hint} (valid keys: {', '.join(valid)})")


def parse_pairs(pairs: Iterable[str] | Mapping[str, Any]) -> list[tuple[str, Any]]:
    """``["a=1", "b.c=x"]`` (or a mapping) -> ``[("a", "1"), ("b.c", "x")]``; a key twice is an error."""
    items = list(pairs.items()) if isinstance(pairs, AbcMapping) else []
    if not isinstance(pairs, AbcMapping):
        for text in pairs:
            if not isinstance(text, str) or "=" not in text:
                raise ConfigError(f"override {text!r} is not of the form key=value")
            k, v = text.split("=", 1)
            items.append((k.strip(), v.strip()))
    seen = set()
    for k, _ in items:
        if not k:
            raise ConfigError("an override has an empty key (expected key=value)")
        if k in seen:
            raise ConfigError(f"key {k!r} is given twice; give each key once")
        seen.add(k)
    return items


def convert(value: Any, hint, key: str, current: Any = None) -> Any:
    """``value`` (a string from the command line, or already typed) as type ``hint``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union:
        inner = [a for a in args if a is not type(None)]
        if isinstance(value, str) and value.strip().lower() in ("none", "null") and type(None) in args:
            return None
        return convert(value, inner[0], key, current) if len(inner) == 1 else value
    if not isinstance(value, str):
        return tuple(value) if origin is tuple and isinstance(value, list) else value
    text = value.strip()
    try:
        if hint is bool:
            low = text.lower()
            if low in _TRUE:
                return True
            if low in _FALSE:
                return False
            raise ValueError(text)
        if hint is int:
            return int(text)
        if hint is float:
            return float(text)
        if hint is str or hint is Any:
            return text
        if origin is tuple:
            elem = args[0] if args else str
            return tuple(convert(x, elem, key) for x in text.split(",") if x.strip())
        if origin in (dict, AbcMapping) or hint in (dict, Mapping):
            vt = args[1] if len(args) == 2 else str
            base = dict(current or {})
            if ":" not in text:  # one value for every key
                if not base:
                    raise ValueError(text)
                return {k: convert(text, vt, key) for k in base}
            for part in text.split(","):
                k, _, v = part.partition(":")
                k = k.strip()
                if base and k not in base:
                    raise _unknown(k, list(base), f"{key}")
                base[k] = convert(v, vt, key)
            return base
    except ConfigError:
        raise
    except (ValueError, TypeError):
        name = getattr(hint, "__name__", str(hint))
        raise ConfigError(f"{key}={value!r}: cannot convert to {name}") from None
    return text


def _apply(cfg, items: list[tuple[list[str], Any, str]], prefix: str, root, where: str):
    """``cfg`` with ``items`` ``(path below cfg, value, full key)`` applied: nested sections first, then one
    :func:`dataclasses.replace` of ``cfg`` with every change, so its ``__post_init__`` validates the
    combination once (cross-field checks never see a half-applied config, whatever the key order)."""
    hints = _hints(type(cfg))
    names = [f.name for f in dataclasses.fields(cfg) if f.init]
    groups: dict[str, list] = {}
    changes = {}
    for path, value, full in items:
        head = path[0]
        if head not in names:
            raise _unknown(full, keys(root), where)
        hint = hints[head]
        if dataclasses.is_dataclass(hint):
            if len(path) == 1:
                raise ConfigError(f"{full!r} is a section; set one of its keys: "
                                  f"{', '.join(full + '.' + k for k in keys(hint))}")
            groups.setdefault(head, []).append((path[1:], value, full))
        else:
            if len(path) > 1:
                raise _unknown(full, keys(root), where)
            changes[head] = convert(value, hint, full, getattr(cfg, head))
    for head, sub in groups.items():
        changes[head] = _apply(getattr(cfg, head), sub, f"{prefix}{head}.", root, where)
    if not changes:
        return cfg
    try:
        return dataclasses.replace(cfg, **changes)
    except (ValueError, TypeError) as e:
        given = ", ".join(f"{full}={value!r}" for _, value, full in items)
        raise ConfigError(f"{given}: {e}") from None


def apply_overrides(cfg, pairs: Iterable[str] | Mapping[str, Any], where: str | None = None):
    """``cfg`` with every dotted ``key=value`` of ``pairs`` applied (validated; see the module doc)."""
    where = where or type(cfg).__name__
    items = [(k.split("."), v, k) for k, v in parse_pairs(pairs)]
    return _apply(cfg, items, "", cfg, where)


def to_dict(cfg) -> dict:
    """A JSON-ready dict of a (nested) config (tuples become lists, mappings dicts)."""
    return dataclasses.asdict(cfg, dict_factory=lambda kv: {k: (dict(v) if isinstance(v, AbcMapping) else v)
                                                            for k, v in kv})


def from_dict(cls, data: Mapping, where: str | None = None):
    """Rebuild a config of class ``cls`` from :func:`to_dict` output; unknown keys fail."""
    where = where or cls.__name__
    if not isinstance(data, AbcMapping):
        raise ConfigError(f"{where}: expected an object, got {type(data).__name__}")
    hints = _hints(cls)
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    extra = sorted(set(data) - fields)
    if extra:
        raise _unknown(extra[0], sorted(fields), where)
    kw = {}
    for name, value in data.items():
        h = hints[name]
        if dataclasses.is_dataclass(h):
            kw[name] = from_dict(h, value, f"{where}.{name}")
        elif typing.get_origin(h) is tuple and isinstance(value, list):
            kw[name] = tuple(value)
        else:
            kw[name] = value
    try:
        return cls(**kw)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{where}: {e}") from None
