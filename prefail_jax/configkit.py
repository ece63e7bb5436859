"""The configuration kit every typed config of the project is built with.

One error class, the range and scalar checks, ``section.field=value`` override parsing, and a generic
nested ``from_dict`` / ``with_overrides`` for a config whose fields are sections (frozen dataclasses
that validate themselves when built, in ``__post_init__``). JSON round-trips: lists read back become
tuples where the field's default is a tuple.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Iterable, Mapping


class ConfigError(ValueError):
    """A configuration value is unknown, malformed or out of range; the message names the field."""


def check_scalar(name: str, value: Any, low: float = -math.inf, high: float = math.inf,
                 integer: bool = False) -> None:
    """A finite number (an integer with ``integer``; never a bool) within [low, high]."""
    kinds = (int,) if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, kinds) or not math.isfinite(value):
        raise ConfigError(f"{name}: expected a finite {'integer' if integer else 'number'}, got {value!r}")
    if value < low or value > high:
        raise ConfigError(f"{name}: {value} must lie within [{low}, {high}]")


def check_range(name: str, value: Any, low: float = -math.inf, high: float = math.inf) -> None:
    """A (low, high) pair of finite numbers, ordered, within [low, high]."""
    if not (isinstance(value, (tuple, list)) and len(value) == 2):
        raise ConfigError(f"{name}: expected a (low, high) pair, got {value!r}")
    lo, hi = value
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in (lo, hi)):
        raise ConfigError(f"{name}: bounds must be finite numbers, got {value!r}")
    if lo > hi:
        raise ConfigError(f"{name}: low {lo} is above high {hi}")
    if lo < low or hi > high:
        raise ConfigError(f"{name}: {value!r} must lie within [{low}, {high}]")


def check_bool(name: str, value: Any) -> None:
    """True or False (not a number or a string that reads like one)."""
    if not isinstance(value, bool):
        raise ConfigError(f"{name}: expected true or false, got {value!r}")


def check_choice(name: str, value: Any, choices: Iterable) -> None:
    """One of ``choices``."""
    choices = tuple(choices)
    if value not in choices:
        raise ConfigError(f"{name}: unknown {value!r}; choose from {choices}")


def split_override(text: str) -> tuple[str, Any]:
    """``"section.field=value"`` -> ``("section.field", value)``, the value parsed as JSON (else text)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected section.field=value, e.g. train.epochs=2")
    key, raw = text.split("=", 1)
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = {"true": True, "false": False}.get(raw.strip().lower(), raw)
    return key.strip(), value


def _known(name: str, data: Any, fields: dict, what: str) -> dict:
    """``fields``, after checking that ``data`` is a mapping holding none but them."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{name}: expected a mapping, got {type(data).__name__}")
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{name}: unknown {what} {unknown}; known: {sorted(fields)}")
    return fields


def build_section(name: str, section_type: type, data: Any):
    """A section dataclass from a mapping: unknown keys refused, lists made tuples where the default is."""
    fields = _known(name, data, {f.name: f for f in dataclasses.fields(section_type)}, "field(s)")
    kwargs = {}
    for key, value in data.items():
        if isinstance(fields[key].default, tuple):
            if not isinstance(value, (list, tuple)):
                raise ConfigError(f"{name}.{key}: expected a sequence, got {value!r}")
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        kwargs[key] = value
    try:
        return section_type(**kwargs)
    except TypeError as err:  # a value of a type the section's own checks do not expect
        raise ConfigError(f"{name}: {err}") from None


def nested_from_dict(cls: type, data: Mapping[str, Any]):
    """A config whose every field is a section, from ``{section: {field: value}}``; absent sections
    keep their defaults."""
    sections = _known("config", data, {f.name: f for f in dataclasses.fields(cls)}, "section(s)")
    return cls(**{name: build_section(name, type(sections[name].default), data[name])
                  for name in sections if name in data})


def apply_overrides(data: dict, overrides: Iterable[str] | Mapping[str, Any]) -> dict:
    """``data`` ({section: {field: value}}) with ``section.field`` overrides applied (strings
    ``section.field=value`` or a mapping); unknown sections and fields are refused."""
    items = overrides.items() if isinstance(overrides, Mapping) else [split_override(o) for o in overrides]
    data = json.loads(json.dumps(data))  # a deep copy
    for key, value in items:
        section, dot, field = key.partition(".")
        if not dot or "." in field:
            raise ConfigError(f"override {key!r}: expected section.field")
        if section not in data:
            raise ConfigError(f"override {key!r}: unknown section {section!r}; known: {sorted(data)}")
        if field not in data[section]:
            raise ConfigError(f"override {key!r}: unknown field {field!r} in {section}; known: {sorted(data[section])}")
        data[section][field] = value
    return data
