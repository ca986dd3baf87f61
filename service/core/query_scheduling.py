"""Query scheduling: a thread pool that runs small requests' chunks ahead of large ones', and starves neither.

With a first-in-first-out pool, a request of 1,000 points that arrives while
a dozen requests of 250k points are in flight waits behind every chunk they
have queued (issue 17's mix: about 100 ms at the median, 0.4-0.7 s at p99, for
a request that takes 5 ms alone). :class:`SmallFirstExecutor` orders its
queue by a *due time* per request instead::

    due = arrival + points / points_per_s

so a request's chunks run ahead of those of any request that is due later.
A small request is due almost at once and overtakes a large one that arrived
up to ``(large points - small points) / points_per_s`` seconds before it;
a large request waits for newer small ones at most that long, then runs
first: nobody starves, and within one due time the order is first in, first
out.

The engine tags nothing: the caller (the HTTP route) wraps each request in
:func:`request_priority`, a ``contextvars`` value that the request's thread
carries into :meth:`SmallFirstExecutor.submit`. Work submitted without a tag
(a model's zero-set cover built in the background, direct library use) is
due when it is submitted.
"""

from __future__ import annotations

import contextlib
import contextvars
import heapq
import itertools
import threading
import time
from concurrent.futures import Executor, Future

# points a second a request is charged for its size: 250k points are due 2.5 s after they arrive, 1,000 after 10 ms
DEFAULT_POINTS_PER_S = 100_000.0

_REQUEST: contextvars.ContextVar[tuple[float, int] | None] = contextvars.ContextVar("lipsdf_request_priority",
                                                                                    default=None)


@contextlib.contextmanager
def request_priority(points: int):
    """Within the block, chunks submitted to a :class:`SmallFirstExecutor` belong to a request of ``points`` rows
    that arrived now."""
    token = _REQUEST.set((time.monotonic(), max(int(points), 0)))
    try:
        yield
    finally:
        _REQUEST.reset(token)


class SmallFirstExecutor(Executor):
    """A fixed pool of threads whose queue runs the chunk of the earliest-due request first.

    Parameters
    ----------
    threads : int
      Worker threads (started at once, daemons).
    points_per_s : float
      The rate a request's size is charged at (see the module docstring): the
      larger it is, the closer the order is to first in, first out.
    thread_name_prefix : str
    """

    def __init__(self, threads: int, *, points_per_s: float = DEFAULT_POINTS_PER_S,
                 thread_name_prefix: str = "lipsdf-query"):
        if int(threads) < 1:
            raise ValueError("threads must be >= 1")
        if not points_per_s > 0:
            raise ValueError("points_per_s must be > 0")
        self.points_per_s = float(points_per_s)
        self._queue: list[tuple[float, int, Future, object, tuple, dict]] = []
        self._order = itertools.count()
        self._ready = threading.Condition()
        self._closed = False
        self._threads = [threading.Thread(target=self._work, name=f"{thread_name_prefix}_{index}", daemon=True)
                         for index in range(int(threads))]
        for thread in self._threads:
            thread.start()

    def due(self) -> float:
        """The due time (``time.monotonic()`` scale) of a chunk submitted now from the calling context."""
        request = _REQUEST.get()
        if request is None:
            return time.monotonic()
        arrival, points = request
        return arrival + points / self.points_per_s

    def submit(self, fn, /, *args, **kwargs) -> Future:
        future: Future = Future()
        due = self.due()
        with self._ready:
            if self._closed:
                raise RuntimeError("cannot schedule new futures after shutdown")
            heapq.heappush(self._queue, (due, next(self._order), future, fn, args, kwargs))
            self._ready.notify()
        return future

    @property
    def queued(self) -> int:
        """Chunks waiting for a thread."""
        with self._ready:
            return len(self._queue)

    def _work(self) -> None:
        while True:
            with self._ready:
                while not self._queue and not self._closed:
                    self._ready.wait()
                if not self._queue:
                    return
                _, _, future, fn, args, kwargs = heapq.heappop(self._queue)
            if not future.set_running_or_notify_cancel():
                continue
            try:
                result = fn(*args, **kwargs)
            except BaseException as exc:  # noqa: BLE001 - handed to the waiting caller, as ThreadPoolExecutor does
                future.set_exception(exc)
            else:
                future.set_result(result)
            del future, fn, args, kwargs

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        with self._ready:
            self._closed = True
            if cancel_futures:
                for _, _, future, *_ in self._queue:
                    future.cancel()
                self._queue.clear()
            self._ready.notify_all()
        if wait:
            for thread in self._threads:
                thread.join()
