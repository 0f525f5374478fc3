"""The boundary to third-party parsers: their output captured, their errors as one line with a location.

Libraries that parse a user's files (lxml under yourdfpy and pytorch-kinematics, libpng under
OpenCV, MuJoCo's compiler) print to the process's stdout/stderr and raise messages that do not
name the file. Every reader of a user's file goes through here, so a bad file gives one line:
the file, what is wrong, and where (line and column where the format has them).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import yaml
from lxml import etree

from pipelines.errors import input_error


@contextmanager
def library_output_captured() -> Iterator[list[str]]:
    """Capture what native libraries write to file descriptors 1 and 2 within the block.

    Yields a list that holds the captured text after the block (for a message, if wanted)."""
    captured: list[str] = []
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 1)
        os.dup2(sink.fileno(), 2)
        try:
            yield captured
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            sink.seek(0)
            captured.append(sink.read().decode(errors="replace"))


def read_text(path: Path, what: str) -> str:
    """A file's text (UTF-8); a binary or otherwise undecodable file is one line naming it."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise input_error(path, f"{what} file is not UTF-8 text (byte {exc.start}; a binary file?)") from None


def parse_xml(path: Path, root_tag: str, what: str) -> etree._Element:
    """The root element of an XML file, parsed strictly (no recovery): a truncated or malformed file is
    one line with lxml's message and its line and column; a root element other than ``root_tag`` too."""
    parser = etree.XMLParser(recover=False, resolve_entities=False, no_network=True)
    try:
        root = etree.parse(str(path), parser).getroot()
    except etree.XMLSyntaxError as exc:
        line, column = exc.position
        message = str(exc.msg).split(", line ")[0]
        raise input_error(path, f"not a valid {what} file: line {line}, column {column}: {message}") from None
    except OSError as exc:
        raise input_error(path, f"cannot read {what} file ({exc})") from None
    if root.tag != root_tag:
        raise input_error(
            path, f"not a {what} file: the root element is <{root.tag}> (line {root.sourceline}), not <{root_tag}>"
        )
    return root


def parse_yaml(path: Path) -> Any:
    """A YAML document; a syntax error is one line with its line and column (1-based)."""
    try:
        return yaml.safe_load(read_text(path, "YAML"))
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        raise input_error(path, f"not valid YAML: {where}{problem}") from None


def parse_json(path: Path, what: str = "JSON") -> Any:
    """A JSON document; a syntax error is one line with its line and column."""
    try:
        return json.loads(read_text(path, what))
    except json.JSONDecodeError as exc:
        raise input_error(path, f"not valid JSON: line {exc.lineno}, column {exc.colno}: {exc.msg}") from None


def parse_toml(path: Path) -> dict[str, Any]:
    """A TOML document; a syntax error is one line with tomllib's message (which gives the line and column)."""
    try:
        return tomllib.loads(read_text(path, "TOML"))
    except tomllib.TOMLDecodeError as exc:
        raise input_error(path, f"not valid TOML: {exc}") from None
