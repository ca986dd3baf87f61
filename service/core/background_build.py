"""Values built once per loaded model, off the request path: the zero-set cover and the far-field bound.

Under load a cover build shares the query pool with everything else and can take minutes; a request that
waited for it would wait that long (the soak's clearance p99 was 145 s). So the first request that asks
starts the build on a thread of its own and goes on without it, as does every request until it is
ready: the engine's reference path gives the same answers, only slower. Benchmarks, warm-ups and tests
that need the value wait for it (:meth:`BackgroundBuild.get` with ``wait=True``; over HTTP
``POST /v1/models/{id}/warm``).
"""

from __future__ import annotations

import inspect
import logging
import threading
import time
import weakref
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")

LOG = logging.getLogger("lipsdf.engine")

NOT_STARTED = "not started"
BUILDING = "building"
READY = "ready"
FAILED = "failed"


class BackgroundBuild(Generic[T]):
    """A value built once, on its own daemon thread, at the first :meth:`get` or :meth:`start`.

    Parameters
    ----------
    name : str
      What is built (``zero_set_cover``), for the thread's name, logs and :meth:`describe`.
    build : callable
      ``() -> T``; may submit work to the query pool (this thread is not one of the pool's).
    describe_value : callable, optional
      ``T -> dict`` of facts about the built value (size, cells) for :meth:`describe`.

    A failed build is logged and not retried (it would fail again the same way): requests keep
    the reference path and :meth:`describe` says ``failed`` and why.
    """

    def __init__(self, name: str, build: Callable[[], T], describe_value: Callable[[T], dict] | None = None):
        self.name = name
        # a method of the object that owns this build is held weakly: a strong reference would make a cycle
        # (owner -> build -> method -> owner), and a replaced or evicted model would then stay in memory
        # until the garbage collector's next full pass (the soak's RSS sawtooth, bench/results/soak.md)
        self._build = weakref.WeakMethod(build) if inspect.ismethod(build) else (lambda: build)
        self._describe_value = describe_value
        self._value: T | None = None
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._seconds: float | None = None

    @property
    def state(self) -> str:
        """``not started``, ``building``, ``ready`` or ``failed``."""
        if self._done.is_set():
            return READY if self._error is None else FAILED
        return NOT_STARTED if self._thread is None else BUILDING

    def start(self) -> None:
        """Start the build unless it was started already."""
        with self._lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=f"lipsdf-build-{self.name}", daemon=True)
                self._thread.start()

    def get(self, wait: bool = False, timeout: float | None = None) -> T | None:
        """The value; None while it is being built (or if its build failed), unless ``wait``.

        Parameters
        ----------
        wait : bool
          Wait for the build (started here if need be).
        timeout : float, optional
          Seconds to wait at most; None: as long as it takes.

        Raises
        ------
        BaseException
          With ``wait``, what the build raised.
        """
        value = self._value
        if value is not None:
            return value
        self.start()
        if wait:
            self._done.wait(timeout)
            if self._error is not None:
                raise self._error
        return self._value

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until the build has ended (ready or failed), starting it if need be; True if it has."""
        self.start()
        return self._done.wait(timeout)

    def describe(self) -> dict:
        """``{"state": ..., "seconds": build time once ended, "error": why it failed, **facts}``."""
        out: dict = {"state": self.state}
        if self._seconds is not None:
            out["seconds"] = round(self._seconds, 3)
        if self._error is not None:
            out["error"] = f"{self._error.__class__.__name__}: {self._error}"
        if self._value is not None and self._describe_value is not None:
            out.update(self._describe_value(self._value))
        return out

    def _run(self) -> None:
        started = time.perf_counter()
        try:
            build = self._build()
            if build is None:
                raise RuntimeError(f"the {self.name}'s owner was freed before its build ran")
            self._value = build()
        except BaseException as exc:  # noqa: BLE001 - recorded and reported; requests go on without it
            self._error = exc
            if _executor_shut_down(exc):  # its owner is closing (a server stopping, a benchmark ending)
                LOG.info("building the %s stopped: the query threads were shut down", self.name)
            else:
                LOG.warning("building the %s failed; queries go on without it: %s", self.name, exc)
        finally:
            self._seconds = time.perf_counter() - started
            self._done.set()


def _executor_shut_down(exc: BaseException) -> bool:
    """Whether ``exc`` is what an executor raises at a submission after its shutdown (concurrent.futures' words)."""
    return isinstance(exc, RuntimeError) and "after shutdown" in str(exc)
