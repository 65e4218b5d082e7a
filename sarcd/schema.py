"""Declarative configuration schema: dataclass fields carry their unit, range and doc.

Every option of every YAML file is declared once, as a field of a frozen dataclass built with
:func:`option`. :func:`build` turns a parsed YAML mapping into such a dataclass and rejects
unknown keys, wrong types and out-of-range values with an error naming the file and the key,
so a typo in a gain can never be silently ignored.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value that cannot be used; says where and why."""

    def __init__(self, source: str, key: str, reason: str) -> None:
        self.source, self.key, self.reason = source, key, reason
        # A cross-field check raised outside build() (dataclasses.replace) knows no source.
        where = f"{source}: {key}" if key and source else key or source
        super().__init__(f"{where}: {reason}")


def option(
    default: Any = dataclasses.MISSING,
    *,
    unit: str = "",
    doc: str,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    choices: tuple[str, ...] | None = None,
    length: int | None = None,
    kinds: Mapping[str, type] | None = None,
) -> Any:
    """A dataclass field with its validation rules and documentation.

    ``kinds`` makes the field a kind-tagged section (its type a :class:`Tagged`): the YAML
    mapping's ``kind`` picks the dataclass, and the other keys are that dataclass's fields.
    """
    meta = {"unit": unit, "doc": doc, "ge": ge, "gt": gt, "le": le, "lt": lt,
            "choices": choices, "length": length, "kinds": kinds}
    # Frozen dataclasses are hashable, so a nested section can be a plain shared default.
    return dataclasses.field(default=default, metadata=meta)


@dataclasses.dataclass(frozen=True)
class Tagged:
    """A kind-tagged section: which kind, and that kind's parameters."""

    kind: str
    params: Any


NULL_SECTION = "expected a mapping, got null (leave the key out for the defaults)"


def build_tagged(cls: type[T], kinds: Mapping[str, type], data: Any, source: str = "<config>",
                 prefix: str = "") -> T:
    """Build a :class:`Tagged` subclass; a key that belongs to another kind is an error."""
    if data is None:
        raise ConfigError(source, prefix, NULL_SECTION)
    if not isinstance(data, Mapping):
        raise ConfigError(source, prefix, "expected a mapping with a 'kind' key")
    kind = data.get("kind")
    if not isinstance(kind, str) or kind not in kinds:
        raise ConfigError(source, _join(prefix, "kind"),
                          f"must be one of {', '.join(kinds)}; got {kind!r}")
    rest = {k: v for k, v in data.items() if k != "kind"}
    return cls(kind, build(kinds[kind], rest, source, prefix))  # type: ignore[call-arg]


def _check_range(value: float | int, meta: Mapping[str, Any], source: str, key: str) -> None:
    if not math.isfinite(value):
        raise ConfigError(source, key, f"must be finite, got {value}")
    for bound, test, words in (
        ("ge", lambda v, b: v >= b, "at least"),
        ("gt", lambda v, b: v > b, "greater than"),
        ("le", lambda v, b: v <= b, "at most"),
        ("lt", lambda v, b: v < b, "less than"),
    ):
        limit = meta.get(bound)
        if limit is not None and not test(value, limit):
            raise ConfigError(source, key, f"must be {words} {limit}, got {value}")


def _number(raw: Any, kind: type, source: str, key: str) -> float | int:
    # YAML gives bool for yes/no; a bool is an int in Python but never a valid gain.
    if isinstance(raw, bool) or not isinstance(raw, (int, float)):
        raise ConfigError(source, key, f"expected a number, got {type(raw).__name__} {raw!r}")
    if kind is int:
        if isinstance(raw, float) and not raw.is_integer():
            raise ConfigError(source, key, f"expected an integer, got {raw!r}")
        return int(raw)
    return float(raw)


def _convert(tp: Any, raw: Any, meta: Mapping[str, Any], source: str, key: str) -> Any:
    origin = typing.get_origin(tp)
    if meta.get("kinds"):
        return build_tagged(tp, meta["kinds"], raw, source, key)
    if dataclasses.is_dataclass(tp):
        if raw is None:  # `bus:` with nothing under it, or `bus: null`: never the defaults
            raise ConfigError(source, key, NULL_SECTION)
        return build(tp, raw, source, key)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if raw is None:
            return None
        return _convert(args[0], raw, meta, source, key)
    if tp is bool:
        if not isinstance(raw, bool):
            raise ConfigError(source, key, f"expected true or false, got {raw!r}")
        return raw
    if tp in (int, float):
        value = _number(raw, tp, source, key)
        _check_range(value, meta, source, key)
        return value
    if tp is str:
        if not isinstance(raw, str):
            raise ConfigError(source, key, f"expected a string, got {raw!r}")
        choices = meta.get("choices")
        if choices and raw not in choices:
            raise ConfigError(source, key, f"must be one of {', '.join(choices)}; got {raw!r}")
        return raw
    if origin is tuple:
        if not isinstance(raw, (list, tuple)):
            raise ConfigError(source, key, f"expected a list, got {raw!r}")
        length = meta.get("length")
        if length is not None and len(raw) != length:
            raise ConfigError(source, key, f"expected {length} values, got {len(raw)}")
        (item_tp, *_rest) = typing.get_args(tp)
        return tuple(_convert(item_tp, x, meta, source, f"{key}[{n}]") for n, x in enumerate(raw))
    raise TypeError(f"unsupported option type {tp!r} for {key}")


def build(cls: type[T], data: Any, source: str = "<config>", prefix: str = "") -> T:
    """Build ``cls`` from a mapping, validating every key; missing keys take their default."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(source, prefix, f"expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for name in data:
        if name not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(source, _join(prefix, str(name)), f"unknown key (known: {known})")
    values = {}
    for name, f in fields.items():
        key = _join(prefix, name)
        if name in data:
            values[name] = _convert(hints[name], data[name], f.metadata, source, key)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(source, key, "required key is missing")
    try:
        obj = cls(**values)
    except ConfigError as exc:  # a cross-field check that names its key
        raise ConfigError(source, _join(prefix, exc.key), exc.reason) from None
    except ValueError as exc:  # cross-field checks in __post_init__
        raise ConfigError(source, prefix, str(exc)) from None
    return obj


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def as_dict(obj: Any) -> Any:
    """A dataclass as plain YAML/JSON-able data (a tagged section as its YAML mapping)."""
    if isinstance(obj, Tagged):
        return {"kind": obj.kind, **as_dict(obj.params)}
    if dataclasses.is_dataclass(obj):
        return {f.name: as_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [as_dict(x) for x in obj]
    return obj
