"""CLI options made from a request's declared fields (:mod:`pipelines.step_params`): one declaration
serves the command line, the pipeline files and the recipe.

Conversions that every step shares live here: ``tuple[X, ...]`` fields are repeatable options,
``dict[str, X]`` fields repeatable ``NAME=VALUE`` options, and the fields of a group are options of
their own (named ``GROUP__FIELD`` inside, flagged as declared)."""

from __future__ import annotations

import dataclasses
import functools
import inspect
import typing
from collections.abc import Callable, Iterator
from dataclasses import MISSING
from pathlib import Path
from typing import Any

import typer

from pipelines.config_files import read_mapping
from pipelines.errors import PdxError
from pipelines.step_params import (
    Param,
    check_keys,
    declared,
    file_keys,
    flag_of,
    group_type,
    request_from_table,
    unwrap_optional,
)

SEP = "__"  # joins a group's name and its field's name into one CLI parameter name


def _leaves(cls: type, prefix: str = "") -> Iterator[tuple[str, dataclasses.Field, Param, Any]]:
    """(CLI parameter name, field, Param, type) of every option of ``cls``, groups flattened."""
    for f, p, tp in declared(cls):
        group = group_type(tp)
        if group is not None:
            yield from _leaves(group, prefix + f.name + SEP)
        elif p.on_cli:
            yield prefix + f.name, f, p, tp


def _default(f: dataclasses.Field) -> Any:
    if f.default is not MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not MISSING else ...


def pairs(values: list[str], flag: str) -> dict[str, str]:
    """``NAME=VALUE`` strings -> {NAME: VALUE}; a PdxError naming the flag for a malformed or repeated one."""
    out: dict[str, str] = {}
    for v in values:
        name, sep, value = v.partition("=")
        if not sep or not name or not value:
            raise PdxError(f"{flag} '{v}': expected NAME=VALUE")
        if name in out:
            raise PdxError(f"{flag}: '{name}' given twice")
        out[name] = value
    return out


def _cli_form(f: dataclasses.Field, p: Param, tp: Any) -> tuple[Any, Any, Callable[[Any], Any] | None]:
    """(annotation, default, CLI value -> field value) of one option."""
    default = _default(f)
    if p.cli is not None:
        annotation = p.cli_type if p.cli_type is not None else tp
        if default is not ... and typing.get_origin(annotation) is list:
            default = []  # repeatable options start empty; ``cli`` makes the field value
        return annotation, default, p.cli
    base, _ = unwrap_optional(tp)
    origin = typing.get_origin(base)
    if origin is tuple:
        return list[typing.get_args(base)[0]], (list(default) if default is not ... else ...), tuple
    if origin is dict:
        inner, flag = typing.get_args(base)[1], flag_of(f, p)
        return list[str], [], lambda v: {n: inner(x) for n, x in pairs(v, flag).items()}
    return tp, default, None


def cli_parameters(cls: type) -> list[inspect.Parameter]:
    """typer parameters (positional arguments and options) for the declared fields of ``cls``."""
    out = []
    for name, f, p, tp in _leaves(cls):
        flag = flag_of(f, p)
        annotation, default, _ = _cli_form(f, p, tp)
        if flag == "":
            info = typer.Argument(default, help=p.help)
        elif unwrap_optional(tp)[0] is bool and p.negatable:
            opt = flag.lstrip("-")
            info = typer.Option(default, f"--{opt}/--no-{opt}", help=p.help)
        else:
            info = typer.Option(default, *flag.split(), help=p.help)
        out.append(inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=info, annotation=annotation))
    return out


def _nest(cls: type, flat: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Field values of ``cls`` from flat CLI values; a group is built when any of its options is present."""
    out = {}
    for f, p, tp in declared(cls):
        group = group_type(tp)
        if group is not None:
            sub = _nest(group, flat, prefix + f.name + SEP)
            if sub:
                out[f.name] = sub
        elif prefix + f.name in flat:
            value = flat[prefix + f.name]
            convert = _cli_form(f, p, tp)[2]
            out[f.name] = convert(value) if convert is not None else value
    return out


def _build(cls: type, values: dict[str, Any], base: Any = None) -> Any:
    """``cls`` from nested field values, over ``base`` (an instance whose other fields are kept)."""
    kwargs = {}
    for f, _, tp in declared(cls):
        group = group_type(tp)
        if f.name not in values:
            continue
        if group is not None:
            kwargs[f.name] = _build(group, values[f.name], getattr(base, f.name) if base is not None else None)
        else:
            kwargs[f.name] = values[f.name]
    return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)


def request_from_cli(cls: type, values: dict[str, Any], config: Path | None = None, step: str = "") -> Any:
    """A request from the CLI values of :func:`cli_parameters`; with ``config`` (a TOML or YAML file with
    the step's pipeline-file keys) the file gives what the command line does not."""
    nested = _nest(cls, values)
    if config is None:
        return _build(cls, nested)
    top = {f.name: nested[f.name] for f, _, tp in declared(cls) if f.name in nested and group_type(tp) is None}
    from_file = request_from_table(
        cls, _check_config(cls, config, step), config.parent, config.parent, config, step, **top
    )
    return _build(cls, {k: v for k, v in nested.items() if k not in top}, from_file)


def _check_config(cls: type, config: Path, step: str) -> dict[str, Any]:
    table = read_mapping(config)
    check_keys(table, step, file_keys(cls), (), config)
    return table


def command(
    cls: type, extra: list[inspect.Parameter], run: Callable[..., None], doc: str, config_step: str | None = None
) -> Callable[..., None]:
    """A typer command whose options are the declared fields of ``cls`` followed by ``extra``; it calls
    ``run(request, **extra_values)``. With ``config_step`` it takes ``--config FILE`` too: the step's
    pipeline-file keys, overridden by the options given on the command line."""
    params = cli_parameters(cls) + extra
    if config_step is not None:
        params.append(
            option_parameter(
                "config",
                Path | None,
                typer.Option(
                    None, "--config", help="Options as a TOML or YAML file (the pipeline-file keys); flags override it."
                ),
            )
        )
    names = {name for name, *_ in _leaves(cls)}

    def cmd(ctx: typer.Context, **kwargs: Any) -> None:
        config = kwargs.pop("config", None) if config_step is not None else None
        given = {
            k: v
            for k, v in kwargs.items()
            # typer vendors its own click: the parameter source is compared by name
            if k in names and (config is None or getattr(ctx.get_parameter_source(k), "name", "") != "DEFAULT")
        }
        request = request_from_cli(cls, given, config, config_step or "")
        run(
            request,
            **{k: v for k, v in kwargs.items() if k not in names},
            **({"config": config} if config_step else {}),
        )

    ctx_param = inspect.Parameter("ctx", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=typer.Context)
    cmd.__signature__ = inspect.Signature([ctx_param, *params])  # type: ignore[attr-defined]
    cmd.__annotations__ = {"ctx": typer.Context, **{q.name: q.annotation for q in params}}
    cmd.__doc__ = doc
    cmd.__name__ = run.__name__
    return cmd


def with_group(cls: type, name: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """A decorator for a hand-written typer command: it also takes the declared fields of ``cls`` as options
    (declared once, as :func:`command`'s are) and receives them as one instance, its parameter ``name``."""
    extra = [q.replace(name=name + SEP + q.name) for q in cli_parameters(cls)]
    prefix = name + SEP

    def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
        kept = [q for q in inspect.signature(fn).parameters.values() if q.name != name]

        @functools.wraps(fn)
        def cmd(**kwargs: Any) -> Any:
            flat = {k[len(prefix) :]: kwargs.pop(k) for k in list(kwargs) if k.startswith(prefix)}
            return fn(**kwargs, **{name: _build(cls, _nest(cls, flat))})

        params = kept + extra
        cmd.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
        cmd.__annotations__ = {q.name: q.annotation for q in params}
        return cmd

    return wrap


def option_parameter(name: str, annotation: Any, info: Any) -> inspect.Parameter:
    """A further typer parameter for :func:`command` (e.g. ``--format``)."""
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=info, annotation=annotation)


def output_options(help: str, required: bool = True) -> list[inspect.Parameter]:
    """``-o/--output`` (the step's artifact, described by ``help``) and ``--force``, as every step has them."""
    output = typer.Option(... if required else None, "-o", "--output", help=help)
    return [
        option_parameter("output", Path if required else Path | None, output),
        option_parameter("force", bool, typer.Option(False, "--force", help="Replace an existing output.")),
    ]
