"""Per-message work spread over worker processes, its results handed back in the order it came.

A stage whose work on one message is independent of the others (the
segmenter on a frame) is otherwise one serial step: on a 2-core robot it can
use one core, and the pipeline cannot run faster than that step however idle
the other core is. :class:`OrderedPool` runs ``function(item)`` in up to
``workers`` processes and returns the results in submission order, so what
the stage publishes keeps the order it received. Workers are spawned, not
forked: the parent holds a Zenoh session and its threads, which a fork
would copy in an unknown state.

At most ``workers`` items are in flight: :meth:`OrderedPool.submit` waits
for the oldest when the pool is full, so the stage's own bounded queue
still sheds load as before. A worker that raises hands back the exception
with its item's context; a worker process that dies breaks the pool, every
item then in flight comes back with that error, and the next submit starts
a fresh pool. Workers ignore Ctrl-C (the parent finishes what is in flight
and stops them) and, on Linux, end with their parent however it ends (a
kill -9 of the service leaves no orphans). Nothing here imports Zenoh.
"""
from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any


@dataclass
class Done:
    """One finished item: the caller's ``context``, and the ``result`` or the ``error`` it raised."""

    context: Any
    result: Any = None
    error: BaseException | None = None


class OrderedPool:
    """``function(item)`` in ``workers`` spawned processes; :meth:`finished` returns results in submission order.

    ``initializer(*initargs)`` runs once in each worker (set its threads,
    import the stage's modules). ``on_done`` is called, from a pool thread,
    whenever an item finishes: a service uses it to wake its loop.
    """

    def __init__(self, function: Callable[[Any], Any], workers: int, initializer: Callable[..., None] | None = None,
                 initargs: tuple = (), on_done: Callable[[], None] | None = None):
        if int(workers) != workers or workers < 1:
            raise ValueError(f"workers must be a positive integer, got {workers!r}")
        self.function, self.workers = function, int(workers)
        self.initializer, self.initargs, self.on_done = initializer, initargs, on_done
        self._executor: ProcessPoolExecutor | None = None
        self._in_flight: deque[tuple[Any, Future, ProcessPoolExecutor]] = deque()
        self.restarts = 0       # pools started again after a worker process died

    def _pool(self) -> ProcessPoolExecutor:
        if self._executor is None:
            self._executor = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                                 initializer=_start_worker,
                                                 initargs=(os.getpid(), self.initializer, self.initargs))
        return self._executor

    def start(self) -> None:
        """Start every worker now (each runs its initializer), so the first items do not wait for them."""
        pool = self._pool()
        for future in [pool.submit(_nothing) for _ in range(self.workers)]:
            future.result()

    def __len__(self) -> int:
        return len(self._in_flight)

    def submit(self, item: Any, context: Any = None) -> list[Done]:
        """Queue ``item``; returns what finished meanwhile (in order), having waited for the oldest items
        while ``workers`` were already in flight."""
        done = self.finished(wait_for=len(self._in_flight) - self.workers + 1)
        try:
            future = self._pool().submit(self.function, item)
        except BrokenProcessPool:        # it broke after the last item finished: start a fresh one
            self._restart()
            future = self._pool().submit(self.function, item)
        if self.on_done is not None:
            future.add_done_callback(lambda _: self.on_done())
        self._in_flight.append((context, future, self._executor))
        return done

    def finished(self, wait_for: int = 0) -> list[Done]:
        """The items finished so far, oldest first, stopping at the first one still running; waits for the
        oldest ``wait_for`` items first. An item submitted after one still running waits for it, so the
        order is the submission order."""
        done: list[Done] = []
        broken = False
        while self._in_flight and (len(done) < wait_for or self._in_flight[0][1].done()):
            context, future, executor = self._in_flight.popleft()
            try:
                done.append(Done(context, result=future.result()))
            except BrokenProcessPool as exc:
                broken |= executor is self._executor    # not a pool that was already replaced
                done.append(Done(context, error=exc))
            except Exception as exc:     # the function's own error, raised in the worker
                done.append(Done(context, error=exc))
        if broken:
            self._restart()
        return done

    def close(self) -> list[Done]:
        """Wait for every item in flight, stop the workers; returns the items that finished."""
        done = self.finished(wait_for=len(self._in_flight))
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None
        return done

    def _restart(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
        self._executor = None
        self.restarts += 1


def _nothing() -> None:
    """A task that only makes its worker start (and run the initializer)."""


PR_SET_PDEATHSIG = 1    # linux/prctl.h


def _start_worker(parent: int, initializer: Callable[..., None] | None, initargs: tuple) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:      # the parent ended before the line above took effect
            os._exit(1)
    if initializer is not None:
        initializer(*initargs)
