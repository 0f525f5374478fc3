"""What the ``scripts/check_*.py`` scripts share: they run in another library's environment, where pdx is not
installed, so this sits beside them (their folder is on ``sys.path`` when they run)."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path


def run_check(main: Callable[..., int], usage: str) -> None:
    """Run ``main(*paths)`` on the command line's arguments: the usage line when their number is wrong, one
    line ``check failed: …`` (exit 1) when a check fails, else ``main``'s exit status."""
    args = sys.argv[1:]
    if len(args) != main.__code__.co_argcount:
        sys.exit(usage)
    try:
        sys.exit(main(*map(Path, args)))
    except AssertionError as exc:
        sys.exit(f"check failed: {exc}")
