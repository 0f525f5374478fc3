"""pipelines.workers: calls at once in spawned processes, in dependency order, progress relayed, errors raised."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import time
from contextlib import closing
from pathlib import Path

import pytest

from pipelines.errors import PdxError
from pipelines.workers import Call, run_calls, stream_calls


def _write_after(folder: Path, name: str, needs: str | None, progress) -> str:
    """Writes ``folder/name`` once ``folder/needs`` is there (it must be: the call runs after it)."""
    if needs is not None and not (folder / needs).exists():
        raise PdxError(f"{name} started before {needs} was written")
    progress(f"writing {name}")
    time.sleep(0.2)
    (folder / name).write_text(str(os.getpid()))
    return name


def _fail(message: str, progress) -> None:
    raise PdxError(message)


def _fail_late(message: str, progress) -> None:
    time.sleep(0.5)
    raise PdxError(message)


def _die(progress) -> None:
    os._exit(3)


def test_calls_run_in_their_order_of_needs_with_their_progress_relayed(tmp_path: Path) -> None:
    lines: list[str] = []
    calls = [
        Call("a", _write_after, (tmp_path, "a", None)),
        Call("b", _write_after, (tmp_path, "b", "a"), after=("a",)),
        Call("c", _write_after, (tmp_path, "c", None)),
        Call("d", _write_after, (tmp_path, "d", "b"), after=("b",)),
    ]
    assert run_calls(calls, 2, lines.append) == ["a", "b", "c", "d"]
    assert sorted(lines) == [f"{n}: writing {n}" for n in "abcd"]
    assert {(tmp_path / n).read_text() for n in "abcd"} - {str(os.getpid())}  # not in this process
    # one worker: in this process, in order, unprefixed
    serial: list[str] = []
    assert run_calls([Call("e", _write_after, (tmp_path, "e", None))], 2, serial.append) == ["e"]
    assert serial == ["writing e"] and (tmp_path / "e").read_text() == str(os.getpid())


def test_errors_reach_the_caller(tmp_path: Path) -> None:
    with pytest.raises(PdxError, match="bad input"):
        run_calls([Call("x", _fail, ("bad input",)), Call("y", _write_after, (tmp_path, "y", None))], 2, print)
    with pytest.raises(PdxError, match="first"):  # two fail at once: the first in call order, whichever ends first
        run_calls([Call("s", _fail_late, ("first",)), Call("t", _fail, ("second",))], 2, print)
    with pytest.raises(PdxError, match="worker process died .* while these ran: z"):
        run_calls([Call("z", _die), Call("w", _write_after, (tmp_path, "w", None))], 2, print)
    with pytest.raises(ValueError, match="known dependencies"):
        run_calls([Call("p", _fail, ("-",), after=("q",))], 2, print)
    with pytest.raises(ValueError, match="wait for each other"):
        run_calls([Call("p", _fail, ("-",), after=("q",)), Call("q", _fail, ("-",), after=("p",))], 2, print)


def _mark(folder: Path, name: str, progress) -> str:
    (folder / name).write_text(str(os.getpid()))
    time.sleep(0.3)
    return name


def _first(calls, workers: int, n: int) -> list[str]:
    """The first ``n`` results of ``stream_calls``, the stream then closed."""
    taken: list[str] = []
    with closing(stream_calls(calls, workers, print)) as results:
        for r in results:
            taken.append(r)
            if len(taken) == n:
                break
    return taken


def test_streamed_calls_come_in_order_and_stop_soon_after_the_reader(tmp_path: Path) -> None:
    endless = (Call(f"c{k}", _mark, (tmp_path, f"c{k}")) for k in itertools.count())
    assert _first(endless, 2, 3) == ["c0", "c1", "c2"]
    ran = sorted(p.name for p in tmp_path.iterdir())
    assert ran[:3] == ["c0", "c1", "c2"] and len(ran) <= 4  # at most workers - 1 past what was read
    assert {(tmp_path / n).read_text() for n in ran} - {str(os.getpid())}  # in the workers
    serial = tmp_path / "serial"
    serial.mkdir()
    one = (Call(f"s{k}", _mark, (serial, f"s{k}")) for k in itertools.count())
    assert _first(one, 1, 2) == ["s0", "s1"]  # one worker: here, one call per result read
    assert sorted(p.name for p in serial.iterdir()) == ["s0", "s1"]
    assert (serial / "s0").read_text() == str(os.getpid())


def test_a_streamed_call_that_fails_or_loses_its_worker_is_raised_when_due(tmp_path: Path) -> None:
    calls = [
        Call("a", _mark, (tmp_path, "a")),
        Call("b", _fail_late, ("bad input",)),
        Call("c", _mark, (tmp_path, "c")),
    ]
    results = stream_calls(calls, 2, print)
    assert next(results) == "a"
    with pytest.raises(PdxError, match="bad input"):
        next(results)
    with pytest.raises(PdxError, match="worker process died .* while these ran: z, w"):
        _first([Call("z", _die), Call("w", _mark, (tmp_path, "w"))], 2, 2)
    with pytest.raises(ValueError, match="1 or more"):
        next(stream_calls([], 0, print))


PARENT = """
import os, sys, time
from pathlib import Path
from pipelines.workers import Call, run_calls, stream_calls

def nap(folder, name, progress):
    (Path(folder) / f"{name}.pid").write_text(str(os.getpid()))
    time.sleep(120)

if __name__ == "__main__":
    run_calls([Call("a", nap, (sys.argv[1], "a")), Call("b", nap, (sys.argv[1], "b"))], 2, print)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_workers_end_when_their_parent_is_killed(tmp_path: Path) -> None:
    """A parent killed by SIGKILL runs no clean-up; its workers end with it instead of sleeping on."""
    import psutil

    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)])
    try:
        deadline = time.monotonic() + 120
        while not all((tmp_path / f"{n}.pid").exists() for n in "ab"):
            assert proc.poll() is None and time.monotonic() < deadline, "the workers never started"
            time.sleep(0.1)
        pids = [int((tmp_path / f"{n}.pid").read_text()) for n in "ab"]
        proc.send_signal(signal.SIGKILL)
        proc.wait()

        def alive(pid: int) -> bool:
            try:
                return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
            except psutil.NoSuchProcess:
                return False

        deadline = time.monotonic() + 20
        while any(alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(alive(p) for p in pids), "a worker outlived its killed parent"
    finally:
        if proc.poll() is None:
            proc.kill()
