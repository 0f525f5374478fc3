"""CLI options made from a request's declared fields (:mod:`pipelines.step_params`): one declaration
serves the command line, the pipeline files and the recipe."""

from __future__ import annotations

import inspect
import typing
from collections.abc import Callable
from dataclasses import MISSING
from typing import Any

import typer

from pipelines.step_params import declared, flag_of, unwrap_optional


def cli_parameters(cls: type) -> list[inspect.Parameter]:
    """typer parameters (positional arguments and options) for the declared fields of ``cls``."""
    out = []
    for f, p, tp in declared(cls):
        flag = flag_of(f, p)
        required = f.default is MISSING and f.default_factory is MISSING
        default = ... if required else (f.default if f.default is not MISSING else f.default_factory())
        annotation = p.cli_type if p.cli_type is not None else tp
        if p.cli is not None and not required and p.cli_type is not None and typing.get_origin(p.cli_type) is list:
            default = []  # repeatable options start empty; ``cli`` turns the strings into the field value
        if flag == "":
            info = typer.Argument(default, help=p.help)
        elif unwrap_optional(tp)[0] is bool and p.negatable:
            name = flag.lstrip("-")
            info = typer.Option(default, f"--{name}/--no-{name}", help=p.help)
        else:
            info = typer.Option(default, flag, help=p.help)
        out.append(inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=info, annotation=annotation))
    return out


def request_from_cli(cls: type, values: dict[str, Any]) -> Any:
    """A request from the CLI values of :func:`cli_parameters` (``cli`` converters applied)."""
    out = {}
    for f, p, _ in declared(cls):
        if f.name in values:
            out[f.name] = p.cli(values[f.name]) if p.cli is not None else values[f.name]
    return cls(**out)


def command(cls: type, extra: list[inspect.Parameter], run: Callable[..., None], doc: str) -> Callable[..., None]:
    """A typer command whose options are the declared fields of ``cls`` followed by ``extra``; it calls
    ``run(request, **extra_values)``."""
    params = cli_parameters(cls) + extra
    names = {f.name for f, _, _ in declared(cls)}

    def cmd(**kwargs: Any) -> None:
        request = request_from_cli(cls, {k: v for k, v in kwargs.items() if k in names})
        run(request, **{k: v for k, v in kwargs.items() if k not in names})

    cmd.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    cmd.__annotations__ = {q.name: q.annotation for q in params}
    cmd.__doc__ = doc
    cmd.__name__ = run.__name__
    return cmd


def option_parameter(name: str, annotation: Any, info: Any) -> inspect.Parameter:
    """A further typer parameter for :func:`command` (e.g. ``-o``, ``--force``)."""
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=info, annotation=annotation)
