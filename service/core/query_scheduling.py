"""Query scheduling: a thread pool that runs small requests' chunks ahead of large ones', and starves neither.

With a first-in-first-out pool, a request of 1,000 points that arrives while
a dozen requests of 250k points are in flight waits behind every chunk they
have queued (issue 17's mix: 160-170 ms at the median for a request that
takes 2-5 ms alone). :class:`SmallFirstExecutor` keeps two
queues, one for the chunks of *small* requests (at most ``small_points``
rows) and one for the rest, each first in, first out, and shares the threads
between them by stride scheduling on the time their chunks take: while both
queues hold work, small requests get ``small_share`` of the threads' time and
large ones the rest; either class takes all of it while the other has none.
A small request then waits behind the chunks already running and other small
requests' chunks, not behind large ones', and a large one keeps at least
``1 - small_share`` of the pool however many small requests arrive: nobody
starves. The default gives small requests 0.85: under issue 17's mix (32
closed-loop clients, 2 cores) their p99 fell from 262-343 ms at half each to
168-195 ms, with as many 250k-point requests answered and a flood's 2M-point
requests as fast (bench/results/load.md, session 24; session 17 had seen no
gain from 0.75, measured with the mix's start-up burst in its p99). In the soak, against first in,
first out on the same machine, small requests' median fell 220 -> 23 ms and
the 250k-point requests were answered at the same rate, each waiting 2.2x
longer with about twice as many in flight (bench/results/soak.md).

Ordering by a due time per request (arrival + points / rate, earliest first)
was tried first and is worse under overload: once large requests have waited
past their due time they run ahead of every new small one, and the pool
behaves as first in, first out for them (bench/results/load.md, session 17).

Within the large class, chunks alone would share the threads among every large
request in flight (each keeps ``chunks_per_request`` chunks queued), so all of
them advance together and each holds its whole working set in the engine
(its input in float64, the Morton-ordered copy, its partial answers) for as
long as the slowest. :class:`LargeRequestGate` lets a few large requests into
the engine at a time, first come first served; the others wait on the event
loop holding only their parsed input. The pool does the same work, so large
requests are answered at the same rate, each sooner on average, and the
server's memory follows the number of large requests running, not the number
waiting (bench/results/soak.md, session 21).

The engine tags nothing: the caller (the HTTP route) wraps each request in
:func:`request_priority`, a ``contextvars`` value that the request's thread
carries into :meth:`SmallFirstExecutor.submit`. Work submitted without a tag
(a model's zero-set cover built in the background, direct library use) is
large: it never delays a small request by more than its share.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import contextvars
import threading
import time
from concurrent.futures import Executor, Future

from .load_limits import DeadlineExceeded, time_left

# a request of at most this many rows is small: the mix's 1-1000-point queries and 100-ray raycasts
DEFAULT_SMALL_POINTS = 16_384
# the threads' time small requests get while large ones also wait (module docstring: why 0.85)
DEFAULT_SMALL_SHARE = 0.85

_REQUEST_POINTS: contextvars.ContextVar[int | None] = contextvars.ContextVar("lipsdf_request_points", default=None)

SMALL, LARGE = 0, 1


@contextlib.contextmanager
def request_priority(points: int):
    """Within the block, chunks submitted to a :class:`SmallFirstExecutor` belong to a request of ``points`` rows."""
    token = _REQUEST_POINTS.set(max(int(points), 0))
    try:
        yield
    finally:
        _REQUEST_POINTS.reset(token)


class SmallFirstExecutor(Executor):
    """A fixed pool of threads shared by stride scheduling between small requests' chunks and large ones'.

    Parameters
    ----------
    threads : int
      Worker threads (started at once, daemons).
    small_points : int
      Requests of at most this many rows are small.
    small_share : float
      In (0, 1): the share of the threads' time small requests get while
      large ones also wait (see the module docstring).
    thread_name_prefix : str
    """

    def __init__(self, threads: int, *, small_points: int = DEFAULT_SMALL_POINTS,
                 small_share: float = DEFAULT_SMALL_SHARE,
                 thread_name_prefix: str = "lipsdf-query"):
        if int(threads) < 1:
            raise ValueError("threads must be >= 1")
        if not 0.0 < small_share < 1.0:
            raise ValueError("small_share must be in (0, 1)")
        self.small_points = int(small_points)
        self._weights = (float(small_share), 1.0 - float(small_share))
        self._queues: tuple[collections.deque, collections.deque] = (collections.deque(), collections.deque())
        # virtual time of each class: the time its chunks took, over its weight
        self._passes = [0.0, 0.0]
        self._running = [0, 0]
        self._ready = threading.Condition()
        self._closed = False
        self._threads = [threading.Thread(target=self._work, name=f"{thread_name_prefix}_{index}", daemon=True)
                         for index in range(int(threads))]
        for thread in self._threads:
            thread.start()

    def request_class(self) -> int:
        """``SMALL`` or ``LARGE``: the class of a chunk submitted now from the calling context."""
        points = _REQUEST_POINTS.get()
        return SMALL if points is not None and points <= self.small_points else LARGE

    def submit(self, fn, /, *args, **kwargs) -> Future:
        future: Future = Future()
        kind = self.request_class()
        with self._ready:
            if self._closed:
                raise RuntimeError("cannot schedule new futures after shutdown")
            other = 1 - kind
            if not self._queues[kind] and not self._running[kind] and (self._queues[other] or self._running[other]):
                # a class that was idle starts level with the busy one: no credit banked while it had no work
                self._passes[kind] = max(self._passes[kind], self._passes[other])
            self._queues[kind].append((future, fn, args, kwargs))
            self._ready.notify()
        return future

    @property
    def queued(self) -> int:
        """Chunks waiting for a thread."""
        with self._ready:
            return len(self._queues[SMALL]) + len(self._queues[LARGE])

    def _next(self) -> tuple[int, tuple] | None:
        """The class and chunk to run next, or None once closed and drained; called with the lock held."""
        while not (self._queues[SMALL] or self._queues[LARGE]) and not self._closed:
            self._ready.wait()
        waiting = [kind for kind in (SMALL, LARGE) if self._queues[kind]]
        if not waiting:
            return None
        kind = min(waiting, key=lambda k: self._passes[k])
        self._running[kind] += 1
        return kind, self._queues[kind].popleft()

    def _work(self) -> None:
        while True:
            with self._ready:
                picked = self._next()
            if picked is None:
                return
            kind, (future, fn, args, kwargs) = picked
            started = time.perf_counter()
            try:
                if future.set_running_or_notify_cancel():
                    try:
                        result = fn(*args, **kwargs)
                    except BaseException as exc:  # noqa: BLE001 - handed to the waiting caller, as ThreadPoolExecutor does
                        future.set_exception(exc)
                    else:
                        future.set_result(result)
            finally:
                with self._ready:
                    self._running[kind] -= 1
                    self._passes[kind] += (time.perf_counter() - started) / self._weights[kind]
            del future, fn, args, kwargs, picked

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        with self._ready:
            self._closed = True
            if cancel_futures:
                for queue in self._queues:
                    for future, *_ in queue:
                        future.cancel()
                    queue.clear()
            self._ready.notify_all()
        if wait:
            for thread in self._threads:
                thread.join()


class LargeRequestGate:
    """At most ``active`` large requests (more than ``small_points`` rows) run at once, first come first served.

    Parameters
    ----------
    active : int or None
      Large requests allowed in the engine at once (>= 1); None: no gate.
    small_points : int
      Requests of at most this many rows pass without waiting.

    Used from one event loop: :meth:`enter` waits there, so a waiting request
    holds no thread. The wait counts against the calling context's deadline
    (:func:`.load_limits.deadline`): a request still waiting when it passes
    gets :class:`.load_limits.DeadlineExceeded`.
    """

    def __init__(self, active: int | None, *, small_points: int = DEFAULT_SMALL_POINTS):
        if active is not None and int(active) < 1:
            raise ValueError("active must be >= 1 or None")
        self.active = None if active is None else int(active)
        self.small_points = int(small_points)
        self._slots: asyncio.Semaphore | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._waiting = 0

    @property
    def waiting(self) -> int:
        """Large requests waiting for a slot."""
        return self._waiting

    @contextlib.asynccontextmanager
    async def enter(self, points: int):
        """Within the block, a request of ``points`` rows holds a slot if it is large (waiting for one first)."""
        if self.active is None or points <= self.small_points:
            yield
            return
        loop = asyncio.get_running_loop()
        if self._loop is not loop:  # an asyncio semaphore belongs to one loop (a test client may start several)
            self._slots, self._loop = asyncio.Semaphore(self.active), loop
        slots = self._slots
        self._waiting += 1
        try:
            async with asyncio.timeout(time_left()):
                await slots.acquire()
        except TimeoutError:
            raise DeadlineExceeded(
                "the request waited past the server's deadline (LIPSDF_REQUEST_DEADLINE_S) behind other large "
                "requests; send fewer points per request or retry later") from None
        finally:
            self._waiting -= 1
        try:
            yield
        finally:
            slots.release()
