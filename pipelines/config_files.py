"""Reading option files: TOML or YAML, a mapping at the top level."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipelines.errors import input_error
from pipelines.parsing import parse_toml, parse_yaml


def read_mapping(path: Path) -> dict[str, Any]:
    """The top-level mapping of a ``.toml``, ``.yaml`` or ``.yml`` file; every problem names the file."""
    if not path.is_file():
        raise input_error(path, "no such config file")
    if path.suffix.lower() == ".toml":
        data = parse_toml(path)
    elif path.suffix.lower() in (".yaml", ".yml"):
        data = parse_yaml(path) or {}
    else:
        raise input_error(path, "config must be .toml, .yaml or .yml")
    if not isinstance(data, dict):
        raise input_error(path, "config must be a table/mapping of options")
    return data
