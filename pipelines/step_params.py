"""Step parameters declared once, on the step's request dataclass.

Each field of a request carries a :class:`Param` (help text with its unit, CLI flag, pipeline-file key,
whether a path is relative to the pipeline file or to the run's output folder, whether it enters the
artifact's recipe). From that one declaration come the
pipeline-file keys and their conversion (:func:`request_from_table`) and the recipe (:func:`recipe_params`);
``pdx_cli.options`` makes the CLI options from the same declaration.
Adding a parameter to a step is one field, plus its use.

A field whose type is itself a declared dataclass is a *group* (e.g. the calibration's clean-up
settings): its fields are options of their own on the command line, and in a pipeline file they
sit in a sub-table named by the group's key, or beside the step's other keys when that key is "".
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Callable
from dataclasses import MISSING, dataclass, field
from pathlib import Path
from typing import Any

from pipelines.errors import input_error

INPUT, OUTPUT = "input", "output"  # a path relative to the pipeline file / to the run's --out folder


@dataclass(frozen=True)
class Param:
    """How one request field appears on the command line and in a pipeline file."""

    help: str
    flag: str | None = None  # CLI option(s), e.g. "-n --episodes" (default --field-name); "" for a positional argument
    key: str | None = None  # pipeline-file key (default: the flag without dashes, '-' as '_')
    relative_to: str | None = None  # paths: INPUT or OUTPUT (pipeline files only; the CLI takes them as given)
    recipe: bool = True  # recorded in the artifact's recipe
    cli: Callable[[Any], Any] | None = None  # CLI value(s) -> field value (e.g. NAME=PATH strings)
    file: Callable[[Any, Callable[[str], Path]], Any] | None = None  # (file value, path resolver) -> field value;
    # raises TypeError('what it must be') on a value of the wrong type
    cli_type: Any = None  # the CLI's type when it differs from the field's (e.g. list[str])
    negatable: bool = True  # booleans: --name/--no-name
    on_cli: bool = True  # an option of the command (False: pipeline files only)
    in_file: bool = True  # a pipeline-file key (False: command line only)


def param(default: Any = MISSING, *, default_factory: Any = MISSING, **spec: Any) -> Any:
    """A dataclass field with its :class:`Param` (``help`` required; the other keys as Param's)."""
    meta = {"pdx": Param(**spec)}
    if default_factory is not MISSING:
        return field(default_factory=default_factory, metadata=meta)
    return field(default=default, metadata=meta)


def declared(cls: type) -> list[tuple[dataclasses.Field, Param, Any]]:
    """The declared fields of a request class with their Param and resolved type."""
    hints = typing.get_type_hints(cls)
    return [(f, f.metadata["pdx"], hints[f.name]) for f in dataclasses.fields(cls) if "pdx" in f.metadata]


def group_type(tp: Any) -> type | None:
    """The dataclass of a group field's type (see the module docstring), or None."""
    base, _ = unwrap_optional(tp)
    if isinstance(base, type) and dataclasses.is_dataclass(base) and declared(base):
        return base
    return None


def flag_of(f: dataclasses.Field, p: Param) -> str:
    return p.flag if p.flag is not None else "--" + f.name.replace("_", "-")


def key_of(f: dataclasses.Field, p: Param) -> str:
    if p.key is not None:
        return p.key
    flag = flag_of(f, p)
    return flag.split()[-1].lstrip("-").replace("-", "_") if flag else f.name


def recipe_params(request: Any) -> dict[str, Any]:
    """The recipe fields of a request by field name (paths as strings, tuples as lists)."""

    def plain(v: Any) -> Any:
        if isinstance(v, Path):
            return str(v)
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {str(k): plain(x) for k, x in v.items()}
        return v

    out = {}
    for f, p, tp in declared(type(request)):
        if p.recipe:
            value = getattr(request, f.name)
            out[f.name] = recipe_params(value) if group_type(tp) is not None else plain(value)
    return out


def file_keys(cls: type) -> set[str]:
    """The pipeline-file keys of a request class (a flat group's keys included, a sub-table's name)."""
    keys = set()
    for f, p, tp in declared(cls):
        if not p.in_file:
            continue
        group = group_type(tp)
        keys |= file_keys(group) if group is not None and key_of(f, p) == "" else {key_of(f, p)}
    return keys


def unwrap_optional(tp: Any) -> tuple[Any, bool]:
    args = typing.get_args(tp)
    if typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return rest[0], True
    return tp, False


def _convert(value: Any, tp: Any, resolve: Callable[[str], Path], what: str, file: Path) -> Any:
    base, optional = unwrap_optional(tp)
    if value is None and optional:
        return None
    try:
        if base is Path:
            if not isinstance(value, str):
                raise TypeError("a path")
            return resolve(value)
        if base is bool:
            if not isinstance(value, bool):
                raise TypeError("true or false")
            return value
        if base is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError("a whole number")
            return value
        if base is float:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise TypeError("a number")
            return float(value)
        if base is str:
            if not isinstance(value, str):
                raise TypeError("a string")
            return value
        if typing.get_origin(base) is tuple and typing.get_args(base)[-1] is Ellipsis:
            inner = typing.get_args(base)[0]
            if inner is Path and isinstance(value, str):
                value = [value]  # one path where a list of them may stand
            if not isinstance(value, list):
                raise TypeError("a list" + (" of paths" if inner is Path else ""))
            return tuple(_convert(v, inner, resolve, what, file) for v in value)
        if typing.get_origin(base) is dict:
            inner = typing.get_args(base)[1]
            if not isinstance(value, dict):
                raise TypeError("a table NAME = " + ("path" if inner is Path else "value"))
            return {str(k): _convert(v, inner, resolve, f"{what}.{k}", file) for k, v in value.items()}
    except TypeError as exc:
        raise input_error(file, f"{what} must be {exc}, got {value!r}") from None
    raise TypeError(f"{what}: no conversion for {tp}")  # a declaration error, not bad input


def check_keys(table: dict[str, Any], step: str, allowed: set[str], required: tuple[str, ...], file: Path) -> None:
    """One line naming the file and the step for an unknown or a missing key."""
    unknown = set(table) - allowed
    if unknown:
        raise input_error(file, f"[{step}] has unknown keys: {', '.join(sorted(unknown))}")
    for key in required:
        if key not in table:
            raise input_error(file, f"[{step}] lacks '{key}'")


def request_from_table(
    cls: type, table: dict[str, Any], base: Path, out_dir: Path, file: Path, step: str, **given: Any
) -> Any:
    """A request from a pipeline-file table: declared keys only (others are the caller's, e.g. ``output``),
    types checked, paths resolved against the file's folder or the run's output folder; ``given``
    fields are set by the caller (and not read from the table)."""
    values = dict(given)
    for f, p, tp in declared(cls):
        key, group = key_of(f, p), group_type(tp)
        if f.name in given or not p.in_file:
            continue
        if group is not None:
            if key == "":
                values[f.name] = request_from_table(group, table, base, out_dir, file, step)
            elif key in table:
                sub = table[key]
                if not isinstance(sub, dict):
                    raise input_error(file, f"[{step}] {key} must be a table, got {sub!r}")
                check_keys(sub, f"{step}.{key}", file_keys(group), (), file)
                values[f.name] = request_from_table(group, sub, base, out_dir, file, f"{step}.{key}")
            continue
        if key not in table:
            continue

        def resolve(v: str, p: Param = p) -> Path:
            return (out_dir if p.relative_to == OUTPUT else base) / v

        what = f"[{step}] {key}"
        if p.file is None:
            values[f.name] = _convert(table[key], tp, resolve, what, file)
            continue
        try:
            values[f.name] = p.file(table[key], resolve)
        except TypeError as exc:
            raise input_error(file, f"{what} must be {exc}, got {table[key]!r}") from None
    missing = [
        key_of(f, p)
        for f, p, _ in declared(cls)
        if f.name not in values and f.default is MISSING and f.default_factory is MISSING
    ]
    if missing:
        raise input_error(file, f"[{step}] lacks '{missing[0]}'")
    return cls(**values)
