"""What every command shares: turning library errors into one line on stderr, progress output."""

from __future__ import annotations

import functools
import logging
import sys
from collections.abc import Callable
from typing import TypeVar

import typer

from pipelines.errors import PdxError
from pipelines.output_lock import release_all

F = TypeVar("F", bound=Callable[..., object])
DEBUG = {"on": False}  # set by the --debug option of the root command


def say(message: str) -> None:
    """Progress and summaries go to stderr, so stdout stays clean for --json output."""
    typer.echo(message, err=True)


def guarded(fn: F) -> F:
    """Run a command; PdxError -> one line + exit 2, Ctrl-C -> exit 130, anything else -> exit 1."""

    @functools.wraps(fn)
    def wrapper(*args: object, **kwargs: object) -> object:
        try:
            return fn(*args, **kwargs)
        except PdxError as exc:
            if DEBUG["on"]:
                raise
            typer.echo(f"pdx: error: {exc}", err=True)
            # zarr's reads still in flight when one chunk failed are abandoned; asyncio would report each
            # of them on stderr as the interpreter ends, after the one line that says what is wrong
            logging.getLogger("asyncio").setLevel(logging.CRITICAL)
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            typer.echo("pdx: interrupted (no artifact was written)", err=True)
            raise typer.Exit(130) from None
        except (typer.Exit, typer.Abort):
            raise
        except Exception as exc:
            if DEBUG["on"]:
                raise
            typer.echo(
                f"pdx: internal error: {type(exc).__name__}: {exc} (run 'pdx --debug ...' for the traceback)", err=True
            )
            raise typer.Exit(1) from None
        finally:  # outputs claimed and not written (an error on the way) are free again at once
            release_all()

    return wrapper  # type: ignore[return-value]


def stdout(text: str) -> None:
    sys.stdout.write(text + "\n")


def frames_bar(episode: int, episodes: int, done: int, total: int, fps: float) -> None:
    """A progress bar per episode on a terminal (one line per finished episode elsewhere)."""
    width = 30
    filled = int(width * done / max(1, total))
    line = (
        f"episode {episode + 1}/{episodes} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} frames, "
        f"{fps:,.0f} frames/s"
    )
    if sys.stderr.isatty():
        sys.stderr.write("\r" + line + ("\n" if done == total else ""))
        sys.stderr.flush()
    elif done == total:
        sys.stderr.write(line + "\n")


def steps_bar(epoch: int, epochs: int, done: int, total: int, running: dict[str, float]) -> None:
    """A progress bar with the running losses, on a terminal only (epoch lines are printed anyway)."""
    if not sys.stderr.isatty():
        return
    width = 20
    filled = int(width * done / max(1, total))
    losses = " ".join(f"{k} {v:.3g}" for k, v in running.items() if k not in ("phase_acc", "z_std"))
    sys.stderr.write(f"\repoch {epoch + 1}/{epochs} [{'#' * filled}{'.' * (width - filled)}] {losses}\033[K")
    if done >= total:
        sys.stderr.write("\r\033[K")
    sys.stderr.flush()
