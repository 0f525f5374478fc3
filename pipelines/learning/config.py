"""Typed configs: dataclass defaults, overridden from a TOML/YAML file and from ``key.sub=value`` strings.

Unknown keys are errors that name the key and suggest the nearest existing one.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar, get_type_hints

import yaml

from pipelines.config_files import read_mapping
from pipelines.errors import PdxError

C = TypeVar("C")


def flatten(config: Any, prefix: str = "") -> dict[str, Any]:
    """Dotted keys of a (nested) dataclass instance and their values."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            out.update(flatten(value, key + "."))
        else:
            out[key] = value
    return out


def _flatten_mapping(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in data.items():
        if isinstance(v, dict):
            out.update(_flatten_mapping(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _convert(value: Any, target: Any, key: str) -> Any:
    if isinstance(value, str) and target in (int, float):
        try:
            return target(value)
        except ValueError:
            pass
    if isinstance(value, str) and target is not str:
        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError:
            raise PdxError(f"--set {key}: cannot read value '{value}'") from None
    if target is bool:
        if not isinstance(value, bool):
            raise PdxError(f"{key}: expected true or false, got {value!r}")
        return value
    if target is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise PdxError(f"{key}: expected a whole number, got {value!r}")
        return value
    if target is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise PdxError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if target is str:
        return str(value)
    return value


def override(config: C, values: dict[str, Any], source: str = "--set") -> C:
    """A copy of ``config`` with dotted ``values`` applied (types checked against the fields)."""
    known = flatten(config)
    for key in values:
        if key not in known:
            near = difflib.get_close_matches(key, list(known), n=1)
            hint = f"; did you mean '{near[0]}'?" if near else ""
            raise PdxError(f"{source}: no config key '{key}'{hint}")

    def apply(obj: Any, prefix: str) -> Any:
        hints = get_type_hints(type(obj))
        changes = {}
        for f in dataclasses.fields(obj):
            key = f"{prefix}{f.name}"
            current = getattr(obj, f.name)
            if dataclasses.is_dataclass(current):
                changes[f.name] = apply(current, key + ".")
            elif key in values:
                changes[f.name] = _convert(values[key], hints[f.name], key)
        return dataclasses.replace(obj, **changes)

    return apply(config, "")


def parse_sets(items: list[str]) -> dict[str, Any]:
    """``["fdm.hidden=128", ...]`` -> ``{"fdm.hidden": "128", ...}`` (values converted by ``override``)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise PdxError(f"--set '{item}': expected KEY=VALUE, e.g. fdm.hidden=128")
        out[key.strip()] = value.strip()
    return out


def load_overrides(path: Path) -> dict[str, Any]:
    """Dotted overrides from a TOML or YAML file (nested tables or dotted keys)."""
    return _flatten_mapping(read_mapping(path))


def resolve_config(
    presets: Callable[[str], C],
    preset: str,
    config_file: Path | None = None,
    sets: dict[str, Any] | None = None,
    source: str = "--set",
    preset_source: str = "--preset",
) -> C:
    """A preset, then the overrides of ``config_file`` (TOML/YAML), then ``sets`` (dotted keys)."""
    try:
        cfg = presets(preset)
    except ValueError as exc:
        raise PdxError(f"{preset_source}: {exc}") from None
    if config_file is not None:
        cfg = override(cfg, load_overrides(config_file), source=str(config_file))
    return override(cfg, dict(sets or {}), source=source)
