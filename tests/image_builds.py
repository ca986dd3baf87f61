"""Container image builds for tests/test_docker.py, started in the background when the session begins.

A build spends most of its few minutes unpacking wheels and committing layers,
on about one core, so the session starts it (``tests/conftest.py``) before the
first test and runs the docker tests last: the rest of the suite runs
meanwhile, and a docker test waits only for what is left of its image's build.
Builds run one after the other (the worker's reuses the service's dependency
layers) on one daemon thread; a failed build fails the tests that need it, with
its log.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import threading
import time
from concurrent.futures import Future
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BUILD_SCRIPT = REPO.parent / "shared" / "tools" / "container_build.sh"
LOCAL_WHEELS = Path("/opt/wheels")  # the project machines' CPU torch wheel; the CPU index is not reachable here
SERVICE_TAG = "localhost/lipsdf-test:service"
WORKER_TAG = "localhost/lipsdf-test:worker"


def podman_unavailable() -> str | None:
    """Why images cannot be built here, or None."""
    if os.environ.get("LIPSDF_SKIP_DOCKER_TESTS"):
        return "LIPSDF_SKIP_DOCKER_TESTS is set"
    if not BUILD_SCRIPT.is_file():
        return f"{BUILD_SCRIPT} is missing (it builds images with podman on machines without Docker)"
    if os.name != "posix" or os.geteuid() != 0:
        return "podman builds here need root (container_build.sh uses /var/lib/containers)"
    if shutil.which("podman") is None and shutil.which("apt-get") is None:
        return "podman is not installed and there is no apt-get to install it"
    return None


def worker_build_args() -> str:
    """The local CPU torch wheel where the machine has one (its index is not reachable from here)."""
    if not any(LOCAL_WHEELS.glob("torch-2.13.0*.whl")):
        return ""
    return (f"--volume {LOCAL_WHEELS}:/wheels:ro --build-arg TORCH_EXTRA_INDEX_URL= "
            "--build-arg TORCH_FIND_LINKS=/wheels")


class BuildFailed(AssertionError):
    """container_build.sh exited non-zero; the message ends with its log."""


def build(target: str, tag: str, extra_args: str = "") -> str:
    started = time.monotonic()
    result = subprocess.run(["bash", str(BUILD_SCRIPT), str(REPO), target, tag], capture_output=True, text=True,
                            env={**os.environ, "EXTRA_BUILD_ARGS": extra_args}, timeout=3600)
    if result.returncode != 0:
        raise BuildFailed(f"building {target} failed:\n{result.stderr[-6000:]}")
    print(f"built {target} in {time.monotonic() - started:.0f} s")
    return tag


_builds: dict[str, Future] = {}
_lock = threading.Lock()


def start_builds() -> None:
    """Build the service image, then the worker image, on a daemon thread (once per session)."""
    with _lock:
        if _builds:
            return
        _builds.update(service=Future(), worker=Future())
    plan = [("service", SERVICE_TAG, ""), ("worker", WORKER_TAG, worker_build_args())]

    def run():
        for target, tag, extra in plan:
            future = _builds[target]
            try:
                future.set_result(build(target, tag, extra))
            except BaseException as exc:  # the test that waits for it reports it
                future.set_exception(exc)

    threading.Thread(target=run, name="image-builds", daemon=True).start()


def image(target: str) -> str:
    """The tag of ``target``'s image, once built (started here if the session did not start it)."""
    start_builds()
    return _builds[target].result(timeout=3600)
