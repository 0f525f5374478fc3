"""Calls run at once in spawned worker processes, each once the calls it reads have ended, their progress
lines relayed to the caller.

Used by ``pdx run`` (``jobs``: the trainings at once, a stage-2 one after its stage 1), by ``pdx eval
compare --workers`` (the policies' closed-loop evaluations at once) and by ``pdx sim record --workers`` (expert
episodes streamed in seed order, :func:`stream_calls`). Each call is the same as in the calling
process: it takes a ``progress`` keyword, whose lines come back through a queue prefixed by the call's name,
and returns a picklable result; a call's :class:`~pipelines.errors.PdxError` reaches the caller as itself.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from pipelines.errors import PdxError
from pipelines.output_lock import release_all

Progress = Callable[[str], None]

_messages: Any = None  # in a worker process: the queue its progress lines go to


@dataclass(frozen=True)
class Call:
    """``fn(*args, progress=..., **kwargs)``, named ``name`` in the relayed progress lines; ``fn`` must be a
    module-level function (it is pickled into the worker)."""

    name: str
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()
    kwargs: dict[str, Any] = field(default_factory=dict)
    after: tuple[str, ...] = ()  # names of the calls whose results this one reads: it starts once they end


def end_with_parent() -> None:
    """Have the kernel end this worker process (SIGTERM) when the process that spawned it dies, however it
    dies (Linux's ``PR_SET_PDEATHSIG``): a pdx killed by SIGTERM or SIGKILL, which runs no clean-up, leaves
    no worker running on. Elsewhere a no-op. Call it first in a worker's initializer."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    pr_set_pdeathsig = 1
    ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)
    parent = multiprocessing.parent_process()
    if parent is not None and os.getppid() != parent.pid:  # it died before the request was made
        os._exit(1)


def _init(messages: Any, threads: int | None) -> None:
    global _messages
    end_with_parent()
    _messages = messages
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


def _run(call: Call) -> Any:
    try:
        return call.fn(*call.args, progress=lambda m: _messages.put(f"{call.name}: {m}"), **call.kwargs)
    finally:  # the worker lives on for the next call: what this one claimed and did not write is given back
        release_all()


@contextmanager
def _pool(workers: int, say: Progress, threads: int | None) -> Iterator[ProcessPoolExecutor]:
    """A pool of ``workers`` spawned processes whose progress lines reach ``say``; shut down on leaving (the
    calls not started are cancelled, the running ones waited for)."""
    # spawn, not fork: torch and MuJoCo hold thread pools and GL state that a forked child would inherit
    ctx = multiprocessing.get_context("spawn")
    messages = ctx.Queue()

    def relay() -> None:
        while (line := messages.get()) is not None:
            say(line)

    relay_thread = threading.Thread(target=relay, name="worker-progress", daemon=True)
    relay_thread.start()
    try:
        pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init, initargs=(messages, threads))
        try:
            yield pool
        finally:
            pool.shutdown(cancel_futures=True)
    finally:
        messages.put(None)
        relay_thread.join()


def _died(names: list[str]) -> PdxError:
    return PdxError(f"a worker process died (killed, or out of memory?) while these ran: {', '.join(names)}")


def run_calls(calls: list[Call], workers: int, say: Progress, threads: int | None = None) -> list[Any]:
    """The results of ``calls`` in their order, ``workers`` at once, each call once those it comes ``after``
    have ended (in this process, in order, when there is one worker or one call: the order must then put a
    call after those it waits for); ``threads``: torch threads of each worker (None: torch's default).
    On an error the calls not yet started do not start, and once the running ones end the error of the first
    failed call in call order is raised (so it does not depend on which ended first)."""
    if workers < 1:
        raise ValueError(f"workers must be 1 or more, got {workers}")
    names = [c.name for c in calls]
    if len(set(names)) != len(names) or any(d not in names for c in calls for d in c.after):
        raise ValueError(f"calls need distinct names and known dependencies: {names}")
    if workers == 1 or len(calls) <= 1:
        return [c.fn(*c.args, progress=say, **c.kwargs) for c in calls]
    results: dict[str, Any] = {}
    with _pool(min(workers, len(calls)), say, threads) as pool:
        waiting, running, errors, broken = list(calls), {}, {}, []
        while (waiting and not (errors or broken)) or running:
            ready = [] if errors or broken else [c for c in waiting if all(d in results for d in c.after)]
            for call in ready:
                running[pool.submit(_run, call)] = call.name
                waiting.remove(call)
            if not running:
                raise ValueError(f"calls wait for each other: {[c.name for c in waiting]}")
            ended, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in ended:
                name = running.pop(future)
                try:
                    results[name] = future.result()
                except BrokenProcessPool:
                    broken.append(name)
                except Exception as exc:  # raised once the running calls end, the first in call order
                    errors[name] = exc
        if broken:
            raise _died([n for n in names if n in broken])
        for name in names:
            if name in errors:
                raise errors[name]
        return [results[name] for name in names]


def stream_calls(calls: Iterable[Call], workers: int, say: Progress, threads: int | None = None) -> Iterator[Any]:
    """The results of ``calls`` (independent of each other; possibly endless) one by one in their order, with
    ``workers`` computing at once: at most ``workers`` calls are in flight, so a caller that stops reading
    (closes the generator) has had at most ``workers - 1`` results computed that it did not take. A failed
    call raises its error when its result is due; a worker that dies is a :class:`PdxError` naming the calls
    that were in flight. One worker: the calls run in this process, one as each result is asked for."""
    if workers < 1:
        raise ValueError(f"workers must be 1 or more, got {workers}")
    pending = iter(calls)
    if workers == 1:
        for c in pending:
            yield c.fn(*c.args, progress=say, **c.kwargs)
        return
    with _pool(workers, say, threads) as pool:
        flight: deque[tuple[str, Future]] = deque()
        while True:
            while len(flight) < workers and (call := next(pending, None)) is not None:
                flight.append((call.name, pool.submit(_run, call)))
            if not flight:
                return
            name, future = flight[0]
            try:
                result = future.result()
            except BrokenProcessPool:
                raise _died([n for n, _ in flight]) from None
            flight.popleft()
            yield result
