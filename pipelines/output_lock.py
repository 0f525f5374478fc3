"""One writer per output: a lock file beside the output, ``.NAME.lock``, naming the process that writes it.

A command claims its output before it does any work (:func:`claim_output`, called by ``plan_output``), so a
second command aimed at the same path refuses at once with one line naming the first, instead of both
succeeding and the later one silently replacing the other's result. The lock is an advisory ``flock`` on the
file: the kernel drops it when its process ends, however it ends, so a lock left by a killed process is free
to take over (and said so); the file's text (pid, host, start time, command line) is only for the message.

Under ``torchrun`` only rank 0 claims (the other ranks write nothing). Locks are released when the output is
written (:func:`release_output`), when a pool worker's call ends (:func:`release_all`) and at process exit.
"""

from __future__ import annotations

import atexit
import contextlib
import datetime as dt
import fcntl
import logging
import os
import socket
import sys
from collections.abc import Iterator
from pathlib import Path

from pipelines.errors import input_error

_log = logging.getLogger(__name__)
_held: dict[Path, int] = {}  # absolute output path -> open file descriptor of its locked lock file


def lock_path(path: Path) -> Path:
    """The lock file of output ``path``: a hidden sibling (never inside the output, never in its digest)."""
    return path.parent / f".{path.name}.lock"


def _key(path: Path) -> Path:
    return Path(os.path.abspath(path))


def _holder_text() -> str:
    started = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    command = " ".join(["pdx", *sys.argv[1:]])[:200]
    return f"pid {os.getpid()} on host {socket.gethostname()}, since {started}: {command}"


def _read(fd: int) -> str:
    os.lseek(fd, 0, os.SEEK_SET)
    return os.read(fd, 4096).decode(errors="replace").strip()


def claim_output(path: Path | str) -> bool:
    """Take the lock of output ``path`` for this process; False when it held it already (or is not rank 0).

    Raises PdxError naming the holder (pid, host, command) when another live process holds it."""
    if int(os.environ.get("RANK", "0") or 0) != 0:
        return False
    key = _key(Path(path))
    if key in _held:
        return False
    key.parent.mkdir(parents=True, exist_ok=True)
    lock = lock_path(key)
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read(fd) or "another process"
            os.close(fd)
            raise input_error(
                key, f"another pdx command is writing this output ({holder}); wait for it or choose another path"
            ) from None
        try:  # the holder before us may have removed the file between our open and our flock: start again
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    previous = _read(fd)
    if previous:
        _log.warning("%s: took over the lock of a pdx command that no longer runs (%s)", key, previous)
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)
    os.write(fd, (_holder_text() + "\n").encode())
    _held[key] = fd
    return True


def release_output(path: Path | str) -> None:
    """Give the lock of ``path`` back and remove its file (a no-op when this process does not hold it)."""
    key = _key(Path(path))
    fd = _held.pop(key, None)
    if fd is None:
        return
    lock_path(key).unlink(missing_ok=True)  # removed while still locked, so no one takes a file about to vanish
    os.close(fd)


@contextlib.contextmanager
def writing(path: Path | str) -> Iterator[None]:
    """Hold the lock of output ``path`` while the block writes it (``replace_atomic``: outputs that are not
    artifacts, such as a LeRobot folder, a rerun recording, pictures, reports, checkpoints); a lock this
    process held before is kept."""
    taken = claim_output(path)
    try:
        yield
    finally:
        if taken:
            release_output(path)


@atexit.register
def release_all() -> None:
    """Give back every lock this process holds."""
    for key in list(_held):
        release_output(key)
