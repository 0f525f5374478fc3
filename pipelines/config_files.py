"""Reading option files: TOML or YAML, a mapping at the top level."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import yaml

from pipelines.errors import input_error


def read_mapping(path: Path) -> dict[str, Any]:
    """The top-level mapping of a ``.toml``, ``.yaml`` or ``.yml`` file; every problem names the file."""
    if not path.is_file():
        raise input_error(path, "no such config file")
    try:
        if path.suffix.lower() == ".toml":
            data = tomllib.loads(path.read_text())
        elif path.suffix.lower() in (".yaml", ".yml"):
            data = yaml.safe_load(path.read_text()) or {}
        else:
            raise input_error(path, "config must be .toml, .yaml or .yml")
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as exc:
        raise input_error(path, f"cannot parse config ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise input_error(path, "config must be a table/mapping of options")
    return data
