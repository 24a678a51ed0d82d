"""One override language for every configuration: dotted paths into nested frozen dataclasses.

An experiment's configuration is one frozen dataclass whose fields may be frozen dataclasses
in turn (a passive size holds its ``PreCoConfig`` as ``preco``; an active size holds its
planners). An override names a leaf by its path and gives the value as text:
``preco.num_overshoot_steps=48``. ``apply`` converts the text to the leaf's declared type
and rebuilds the config with ``dataclasses.replace`` at every level, so each class's own
checks run on the new value and the result is again frozen and hashable: a static argument
under ``jax.jit``, where two equal configs are one compiled program. The binaries take
overrides as ``--config.PATH=VALUE`` (``experiments/cli.py``); ``changed`` lists the leaves
a config changes from its named base, which the reports name as deviations.

Leaf types: ``int``, ``float`` (finite), ``bool`` (true/false, 1/0, yes/no), ``str``,
``X | None`` (``none``), ``tuple[int, ...]`` and ``tuple[str, ...]`` (comma-separated).
A nested dataclass is not a leaf: name one of its fields.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import typing
from collections.abc import Iterable, Mapping
from typing import Any


class ConfigError(ValueError):
    """A configuration value or override is invalid; the message names the field."""


_BOOLS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(text)
    return value


_CONVERTERS = {int: int, float: _finite_float, str: str, bool: lambda t: _BOOLS[t.lower()]}


def convert(path: str, kind: Any, text: str) -> Any:
    """``text`` as a value of the annotated type ``kind``; ConfigError naming ``path``."""
    text = text.strip()
    args = typing.get_args(kind)
    if type(None) in args:  # X | None
        if text.lower() in ("none", "null"):
            return None
        (kind,) = [a for a in args if a is not type(None)]
        args = typing.get_args(kind)
    if typing.get_origin(kind) is tuple and len(args) == 2 and args[1] is Ellipsis:
        return tuple(convert(path, args[0], t) for t in text.split(",") if t.strip())
    if kind not in _CONVERTERS:
        raise ConfigError(f"{path}: fields of type {kind} cannot be overridden")
    try:
        return _CONVERTERS[kind](text)
    except (KeyError, ValueError):
        raise ConfigError(f"{path}={text!r}: not a valid {kind.__name__}") from None


def leaves(config: Any, prefix: str = "") -> dict[str, Any]:
    """Every leaf of a nested dataclass by its dotted path, in field order:
    ``{"preco.num_overshoot_steps": 30, "preco_steps": 20000, ...}``."""
    out = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out.update(leaves(value, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = value
    return out


def parse(items: Iterable[str]) -> dict[str, str]:
    """``["preco.num_overshoot_steps=48", ...]`` -> ``{path: text}``, in order; ConfigError
    for an item without ``=`` or a path given twice."""
    out: dict[str, str] = {}
    for item in items:
        path, sep, text = item.partition("=")
        path = path.strip()
        if not sep or not path:
            raise ConfigError(f"{item!r}: expected PATH=VALUE")
        if path in out:
            raise ConfigError(f"{path}: given twice")
        out[path] = text
    return out


def _field(config: Any, name: str, path: str) -> dataclasses.Field:
    fields = {f.name: f for f in dataclasses.fields(config)}
    if name not in fields:
        known = list(dict.fromkeys([*fields, *leaves(config)]))
        close = difflib.get_close_matches(name, known, n=3)
        hint = f"; did you mean {' or '.join(close)}?" if close else ""
        raise ConfigError(f"{path}: {type(config).__name__} has no field {name!r}{hint}")
    return fields[name]


def _kind(config: Any, name: str) -> Any:
    return typing.get_type_hints(type(config))[name]


def replace(config: Any, values: Mapping[str, Any], fixed: Mapping[str, str] | None = None) -> Any:
    """``config`` with the leaves at the dotted paths of ``values`` set to those (typed)
    values, rebuilt with ``dataclasses.replace`` at every level. ConfigError (one line)
    for an unknown path, a nested dataclass named as a leaf, a path of ``fixed`` (``{path:
    why it is fixed}``), or a value the config's own checks refuse."""
    fixed = dict(fixed or {})
    groups: dict[str, dict[str, Any]] = {}
    own: dict[str, Any] = {}
    for path, value in values.items():
        if path in fixed:
            raise ConfigError(f"{path}: cannot be changed by an override ({fixed[path]})")
        head, _, rest = path.partition(".")
        f = _field(config, head, path)
        nested = dataclasses.is_dataclass(getattr(config, head))
        if rest and not nested:
            raise ConfigError(f"{path}: {head} is a value, not a group of fields")
        if nested and not rest:
            names = ", ".join(sorted(leaves(getattr(config, head))))
            raise ConfigError(f"{path}: a group of fields; set one of {names}")
        if rest:
            groups.setdefault(f.name, {})[rest] = value
        else:
            own[f.name] = value
    for head, sub in groups.items():
        inner = {p.partition(".")[2]: w for p, w in fixed.items() if p.startswith(head + ".")}
        try:
            own[head] = replace(getattr(config, head), sub, inner)
        except ConfigError as e:
            raise ConfigError(f"{head}.{e}") from None
    try:
        return dataclasses.replace(config, **own)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{', '.join(sorted(own))}: {str(e).splitlines()[0]}") from None


def typed(config: Any, overrides: Mapping[str, str]) -> dict[str, Any]:
    """``{path: text}`` -> ``{path: value}``, each text converted to its leaf's type."""
    out = {}
    for path, text in overrides.items():
        node, parts = config, path.split(".")
        for i, name in enumerate(parts):
            _field(node, name, path)
            if i < len(parts) - 1:
                if not dataclasses.is_dataclass(getattr(node, name)):
                    raise ConfigError(f"{path}: {name} is a value, not a group of fields")
                node = getattr(node, name)
        if dataclasses.is_dataclass(getattr(node, parts[-1])):
            names = ", ".join(sorted(leaves(getattr(node, parts[-1]))))
            raise ConfigError(f"{path}: a group of fields; set one of {names}")
        out[path] = convert(path, _kind(node, parts[-1]), text)
    return out


def apply(config: Any, items: Iterable[str], fixed: Mapping[str, str] | None = None) -> Any:
    """``config`` with the text overrides ``["a.b=value", ...]`` applied (``parse``,
    ``typed``, ``replace``)."""
    return replace(config, typed(config, parse(items)), fixed)


def changed(base: Any, config: Any) -> dict[str, Any]:
    """The leaves where ``config`` differs from ``base`` (same class): ``{path: value}``."""
    a, b = leaves(base), leaves(config)
    return {k: v for k, v in b.items() if a.get(k) != v}


def describe(base: Any, deviations: Mapping[str, Any], base_name: str) -> list[str]:
    """One phrase per deviation from ``base``: ``"preco.num_overshoot_steps = 30 (size
    `medium`: 10)"``, where ``base_name`` is ``"size `medium`"``."""
    was = leaves(base)
    return [f"{k} = {v} ({base_name}: {was[k]})" for k, v in sorted(deviations.items())]


def check_counts(config: Any, zero_allowed: Iterable[str] = ()) -> None:
    """ConfigError unless every ``int`` field of ``config`` (not nested ones) is >= 1, or
    >= 0 for the fields in ``zero_allowed``: a size's counts of episodes, steps, units."""
    zero_allowed = tuple(zero_allowed)
    for f in dataclasses.fields(config):
        v, least = getattr(config, f.name), 0 if f.name in zero_allowed else 1
        if isinstance(v, int) and not isinstance(v, bool) and v < least:
            raise ConfigError(f"{f.name}: must be >= {least}, got {v}")
