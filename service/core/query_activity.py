"""Query activity: server processes say when queries are in flight, and fits on the same host wait for a lull.

On a machine shared by ``lipsdf serve`` and its embedded fit workers, a fit
training beside a busy server raised the small requests' p99 under issue
17's mix from 183-212 ms to 235-386 ms, and neither a niceness of 10 nor
Linux's idle scheduling class helped (bench/results/load.md, sessions 22 and
24): what the fit costs the queries is not the CPU time it takes but what it
does to the cores it shares. So a fit that yields stops at its next pause
point while any server process on the host has a query in flight, and goes
on once they have all been quiet for ``QUIET_S``.

Publishing is one float64 per server process, in a file of its own in a
directory both sides know (``LIPSDF_QUERY_ACTIVITY_DIR``; the service makes
one under /dev/shm for its embedded workers): ``inf`` while the process has
queries in flight, otherwise the ``time.monotonic()`` at which its last one
ended (Linux's monotonic clock is one clock for every process of the host).
Writing it is a store into a shared mapping, a few hundred nanoseconds per
query; a fit reads the directory at most every ``CHECK_INTERVAL_S``. A file
whose process has exited is removed by the next reader.

A fit that only waited would never finish on a server that is never quiet,
so :class:`FitPacer` owes the fit ``min_share`` of the wall time it has
spent waiting, and once the debt reaches ``SLICE_S`` the fit runs that long
whatever the queries do: over a long saturated stretch the fit gets
``min_share`` of the time, in slices; a burst shorter than
``SLICE_S (1 - min_share) / min_share`` (18 s at the default 0.1) is not
disturbed at all.
"""

from __future__ import annotations

import contextlib
import math
import mmap
import os
import struct
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

ACTIVITY_DIRECTORY_VARIABLE = "LIPSDF_QUERY_ACTIVITY_DIR"
# a fit resumes once no query has been in flight for this long: longer than the gaps inside a burst of requests
QUIET_S = 0.05
# the most often a fit reads the directory (its pause points come every few milliseconds in training)
CHECK_INTERVAL_S = 0.01
# a yielding fit that is owed this much running time runs it in one piece (module docstring)
SLICE_S = 2.0
DEFAULT_MIN_SHARE = 0.1
# a waiting fit's job says this (its stage unchanged), so it reads as waiting, not as stuck
WAITING_MESSAGE = "waiting: the server is answering queries"

_SLOT = struct.Struct("<d")
_SUFFIX = ".activity"


def make_activity_directory() -> Path:
    """A fresh directory for one service's query activity: under /dev/shm (memory, per host) where there is one."""
    shared_memory = "/dev/shm"
    base = shared_memory if os.path.isdir(shared_memory) and os.access(shared_memory, os.W_OK) else None
    return Path(tempfile.mkdtemp(prefix="lipsdf-queries-", dir=base))


class QueryActivity:
    """This process's queries in flight, published in ``directory`` for fits on the same host.

    Thread-safe. :meth:`active` is a context manager held for a query's whole run.
    """

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.directory / f"{os.getpid()}{_SUFFIX}"
        self._lock = threading.Lock()
        self._in_flight = 0
        with open(self.path, "w+b") as handle:
            handle.write(_SLOT.pack(-math.inf))
            handle.flush()
            self._map = mmap.mmap(handle.fileno(), _SLOT.size)

    def _publish(self, value: float) -> None:
        if not self._map.closed:  # a query still finishing after :meth:`close` publishes nothing
            self._map[: _SLOT.size] = _SLOT.pack(value)

    @contextlib.contextmanager
    def active(self):
        with self._lock:
            self._in_flight += 1
            if self._in_flight == 1:
                self._publish(math.inf)
        try:
            yield
        finally:
            with self._lock:
                self._in_flight -= 1
                if self._in_flight == 0:
                    self._publish(time.monotonic())

    def close(self) -> None:
        """Stop publishing: remove this process's file."""
        with self._lock:
            if not self._map.closed:
                self._map.close()
                self.path.unlink(missing_ok=True)


class NoQueryActivity:
    """Publishes nothing: a server without fits on its host to yield to."""

    @contextlib.contextmanager
    def active(self):
        yield

    def close(self) -> None:
        pass


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def seconds_quiet(directory: str | os.PathLike, now: float | None = None) -> float:
    """How long every server process publishing in ``directory`` has had no query in flight.

    Returns 0.0 while one has a query in flight, ``inf`` when none publishes
    (or none has answered a query yet). Files of processes that have exited
    are removed.
    """
    now = time.monotonic() if now is None else now
    last_active = -math.inf
    try:
        entries = list(os.scandir(directory))
    except FileNotFoundError:
        return math.inf
    for entry in entries:
        if not entry.name.endswith(_SUFFIX):
            continue
        try:
            pid = int(entry.name[: -len(_SUFFIX)])
            with open(entry.path, "rb") as handle:
                raw = handle.read(_SLOT.size)
        except (ValueError, OSError):
            continue
        if len(raw) != _SLOT.size:
            continue
        if not _process_alive(pid):
            with contextlib.suppress(OSError):
                os.unlink(entry.path)
            continue
        last_active = max(last_active, _SLOT.unpack(raw)[0])
    if last_active == math.inf:
        return 0.0
    return max(0.0, now - last_active)


class FitPacer:
    """Holds a fit at its pause points while server processes on this host answer queries.

    One per worker process, shared by its fits (thread-safe): the time owed is the process's.

    Parameters
    ----------
    directory : path
      Where the server processes publish (:class:`QueryActivity`).
    min_share : float
      Share of the wall time a waiting fit is owed (0: it waits for as long as
      the queries last; 1: it never waits).
    clock, sleep : callables
      ``time.monotonic`` and ``time.sleep``; tests pass their own.
    """

    def __init__(self, directory: str | os.PathLike, *, min_share: float = DEFAULT_MIN_SHARE,
                 quiet_s: float = QUIET_S, slice_s: float = SLICE_S,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        if not 0.0 <= min_share <= 1.0:
            raise ValueError(f"min_share must lie in [0, 1], got {min_share}")
        self.directory = Path(directory)
        self.min_share = float(min_share)
        self.quiet_s = float(quiet_s)
        self.slice_s = float(slice_s)
        self._clock = clock
        self._sleep = sleep
        self._lock = threading.Lock()
        self._next_check = -math.inf
        self._owed_s = 0.0
        self._slice_ends = -math.inf
        self.waited_s = 0.0  # total time held, for the job's record

    def _busy(self, now: float) -> bool:
        return seconds_quiet(self.directory, now) < self.quiet_s

    def pause_point(self, *, on_wait: Callable[[bool], None] | None = None,
                    interrupted: Callable[[], bool] | None = None) -> float:
        """Return at once if the queries are quiet (or a slice is owed); otherwise wait until they are.

        ``on_wait(True)`` is called when the wait begins and ``on_wait(False)``
        when it ends; ``interrupted()`` (cancellation, shutdown) ends it early.
        Returns the seconds waited.
        """
        if self.min_share >= 1.0:
            return 0.0
        with self._lock:  # one thread waits; the others queue behind it and see the lull too
            now = self._clock()
            if now < self._next_check or now < self._slice_ends:
                return 0.0
            self._next_check = now + CHECK_INTERVAL_S
            if not self._busy(now):
                return 0.0
            if on_wait is not None:
                on_wait(True)
            started = now
            rate = self.min_share / (1.0 - self.min_share)
            while self._busy(now) and self._owed_s + (now - started) * rate < self.slice_s:
                if interrupted is not None and interrupted():
                    break
                self._sleep(CHECK_INTERVAL_S)
                now = self._clock()
            waited = now - started
            self.waited_s += waited
            self._owed_s += waited * rate
            if self._owed_s >= self.slice_s:
                self._slice_ends = now + self._owed_s
                self._owed_s = 0.0
            self._next_check = now + CHECK_INTERVAL_S
            if on_wait is not None:
                on_wait(False)
            return waited
