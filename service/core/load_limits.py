"""Load limits: a bound on the query work the server has accepted, and a deadline per request.

Without them a flood of large requests makes every request wait without limit
and the process grows until something gives. With them:

- :class:`Admission` counts the points (rows) of the queries in flight; a
  request that would take the count beyond ``max_points`` is refused at once
  with :class:`Overloaded` (503 and ``Retry-After`` over HTTP), so clients back
  off and retry instead of queueing. A single request larger than the bound is
  admitted when nothing else runs, so no valid request is refused forever.
- :func:`deadline` sets, for the calling context, a time after which the
  engine stops starting new chunks of that request and raises
  :class:`DeadlineExceeded` (503), instead of holding a connection and a
  worker for a client that has long given up. A chunk already running
  finishes (chunks are small: milliseconds).

The engine calls :func:`check_deadline` between chunks; the deadline travels
in a ``contextvars.ContextVar``, which the server's thread pool copies into
the worker thread with the request.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
import threading
import time

from .errors import LipsdfError

_DEADLINE: contextvars.ContextVar[float | None] = contextvars.ContextVar("lipsdf_deadline", default=None)


class Overloaded(LipsdfError):
    """The server holds as much query work as it accepts; ``retry_after_s`` says when to try again."""

    code = "overloaded"

    def __init__(self, message: str, retry_after_s: int = 1):
        super().__init__(message)
        self.retry_after_s = int(retry_after_s)


class DeadlineExceeded(LipsdfError):
    """A request ran past the server's deadline and was abandoned between chunks."""

    code = "deadline_exceeded"

    def __init__(self, message: str, retry_after_s: int = 1):
        super().__init__(message)
        self.retry_after_s = int(retry_after_s)


class Admission:
    """Counts the points of the queries in flight against ``max_points`` (None: no bound).

    Thread-safe; :meth:`admit` is a context manager held for the request's whole run.
    """

    def __init__(self, max_points: int | None = None, retry_after_s: int = 1):
        if max_points is not None and max_points < 1:
            raise ValueError("max_points must be >= 1 or None")
        self.max_points = max_points
        self.retry_after_s = retry_after_s
        self._in_flight = 0
        self._requests = 0
        self._lock = threading.Lock()

    @property
    def in_flight(self) -> int:
        """Points of the admitted requests still running."""
        with self._lock:
            return self._in_flight

    @contextlib.contextmanager
    def admit(self, points: int):
        """Hold ``points`` of the bound while the block runs; raise :class:`Overloaded` if they do not fit."""
        points = max(int(points), 0)
        with self._lock:
            if (self.max_points is not None and self._requests
                    and self._in_flight + points > self.max_points):
                raise Overloaded(f"the server is busy ({self._in_flight} points in flight, limit "
                                 f"{self.max_points}); retry after {self.retry_after_s} s", self.retry_after_s)
            self._in_flight += points
            self._requests += 1
        try:
            yield
        finally:
            with self._lock:
                self._in_flight -= points
                self._requests -= 1


@contextlib.contextmanager
def deadline(seconds: float | None):
    """Within the block, :func:`check_deadline` raises once ``seconds`` have passed (None or inf: never)."""
    limit = None if seconds is None or math.isinf(seconds) else time.monotonic() + float(seconds)
    token = _DEADLINE.set(limit)
    try:
        yield
    finally:
        _DEADLINE.reset(token)


@contextlib.contextmanager
def no_deadline():
    """Within the block there is no deadline (work shared by later requests, such as a model's cover)."""
    token = _DEADLINE.set(None)
    try:
        yield
    finally:
        _DEADLINE.reset(token)


def time_left() -> float | None:
    """Seconds left before the calling context's deadline (never below 0); None where there is none."""
    limit = _DEADLINE.get()
    return None if limit is None else max(0.0, limit - time.monotonic())


def check_deadline() -> None:
    """Raise :class:`DeadlineExceeded` if the calling context's deadline has passed."""
    limit = _DEADLINE.get()
    if limit is not None and time.monotonic() > limit:
        raise DeadlineExceeded("the request ran past the server's deadline (LIPSDF_REQUEST_DEADLINE_S) and was "
                               "stopped; send fewer points per request or retry later")
