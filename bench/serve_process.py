"""A real ``lipsdf serve`` in its own process on a free loopback port, for the benches that drive one over HTTP.

Clients in the bench's process then share no interpreter lock with the server, as they would in production.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import httpx


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def process_sample(pid: int) -> tuple[float, int]:
    """(RSS MB, open file descriptors) of a process."""
    rss = 0.0
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            rss = int(line.split()[1]) / 1024
    return rss, len(os.listdir(f"/proc/{pid}/fd"))


@contextlib.contextmanager
def serve(store: Path, *, query_threads: int = 2, workers: int = 0, settings: dict | None = None,
          start_timeout_s: float = 60.0) -> Iterator[tuple[str, subprocess.Popen]]:
    """Run ``lipsdf serve`` on ``store``; yield (base URL, process); SIGTERM it on exit.

    ``settings`` are extra ``LIPSDF_*`` environment variables (names without the prefix, any case); a
    ``query_threads`` among them replaces ``query_threads`` (``--query-threads``, which the environment would not).
    """
    settings = dict(settings or {})
    query_threads = int(settings.pop("query_threads", query_threads))
    port = free_port()
    environment = {**os.environ, "LIPSDF_LOG_LEVEL": "warning",
                   **{f"LIPSDF_{name.upper()}": str(value) for name, value in settings.items()}}
    # the server's log goes to a file: a pipe nobody reads would stall a long run once its buffer fills
    log = tempfile.TemporaryFile()
    server = subprocess.Popen([sys.executable, "-m", "lipsdf.worker.cli", "serve", "--store", str(store),
                               "--port", str(port), "--query-threads", str(query_threads),
                               "--workers", str(workers)],
                              env=environment, stdout=subprocess.DEVNULL, stderr=log)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + start_timeout_s
        while True:
            try:
                if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or server.poll() is not None:
                log.seek(0)
                raise SystemExit("lipsdf serve did not start:\n" + log.read()[-4000:].decode(errors="replace"))
            time.sleep(0.2)
        yield url, server
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(timeout=60)
        except subprocess.TimeoutExpired:
            server.kill()
        log.close()


def serving_pids(pid: int) -> list[int]:
    """``pid`` and, under ``lipsdf serve --processes N``, its serving children (not its fit workers)."""
    children = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            if b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes():
                children.append(int(child))
    return [pid, *children]


def _summed_status_mb(pid: int, field: str) -> float:
    """A memory line of /proc/PID/status (``VmHWM``, ``VmRSS``) of ``lipsdf serve``, summed over its serving processes, MB."""
    total = 0.0
    for serving in serving_pids(pid):
        for line in Path(f"/proc/{serving}/status").read_text().splitlines():
            if line.startswith(f"{field}:"):
                total += int(line.split()[1]) / 1024
    return total


def peak_rss_mb(pid: int) -> float:
    """Peak resident memory so far (VmHWM) of ``lipsdf serve``, summed over its serving processes, MB."""
    return _summed_status_mb(pid, "VmHWM")


def current_rss_mb(pid: int) -> float:
    """Resident memory now (VmRSS) of ``lipsdf serve``, summed over its serving processes, MB."""
    return _summed_status_mb(pid, "VmRSS")
