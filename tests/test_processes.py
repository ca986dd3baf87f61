"""`lipsdf serve --processes N`: several server processes on one port (lipsdf.service.processes).

A real `lipsdf serve --processes 2` over an analytic sphere bundle: both children answer exactly, a scrape of
either counts the other's requests, a child killed is replaced while the other answers, the fit workers run
once (in the parent), and SIGTERM stops every process and removes the shared metrics directory.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import psutil
import pytest

from lipsdf.service.config import Settings, _cpu_count
from lipsdf.service.processes import child_environment
from tests.service_fixtures import SPHERE_RADIUS, free_port, make_sphere_bundle

REPO = Path(__file__).resolve().parents[1]
CENTER = np.array([0.5, -1.0, 2.0])
SCALE = 1.5
VALUE_REQUESTS = 'lipsdf_http_requests_total{method="POST",route="/v1/models/{model_id}/value",status="200"}'


def exact_distance(points: np.ndarray) -> np.ndarray:
    return np.linalg.norm(points - CENTER, axis=1) - SPHERE_RADIUS * SCALE


def command_line(process: psutil.Process) -> list[str]:
    """Its arguments; none for a process that has exited (a zombie until its parent reaps it)."""
    try:
        return process.cmdline()
    except (psutil.ZombieProcess, psutil.NoSuchProcess):
        return []


def serving_children(parent: psutil.Process) -> list[psutil.Process]:
    """The uvicorn children (multiprocessing's spawned processes) of ``lipsdf serve``."""
    return [child for child in parent.children() if "spawn_main" in " ".join(command_line(child))]


def fit_workers(parent: psutil.Process) -> list[psutil.Process]:
    return [child for child in parent.children(recursive=True) if "worker" in command_line(child)]


def wait_for(condition, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def value_on_new_connection(url: str, points: np.ndarray) -> np.ndarray:
    # a client of its own: a new connection, which whichever child accepts first answers
    response = httpx.post(f"{url}/v1/models/sphere/value", json={"points": points.tolist()}, timeout=30)
    assert response.status_code == 200, response.text
    return np.array(response.json()["distance"])


def value_requests_counted(url: str) -> float:
    text = httpx.get(f"{url}/metrics", timeout=30).text
    return sum(float(line.split()[-1]) for line in text.splitlines() if line.startswith(VALUE_REQUESTS))


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    store = tmp_path_factory.mktemp("store")
    make_sphere_bundle(store / "sphere", center=CENTER, scale=SCALE)
    log = tmp_path_factory.mktemp("log") / "serve.log"
    port = free_port()
    env = {**os.environ, "LIPSDF_LOG_LEVEL": "warning", "LIPSDF_METRICS_PUBLIC": "true", "LIPSDF_WARM_AT_START": "true"}
    with log.open("wb") as stderr:
        process = subprocess.Popen([sys.executable, "-m", "lipsdf.worker.cli", "serve", "--store", str(store),
                                    "--port", str(port), "--processes", "2", "--workers", "1"],
                                   cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=stderr)
    url = f"http://127.0.0.1:{port}"
    parent = psutil.Process(process.pid)

    def started():
        if process.poll() is not None:
            raise AssertionError(f"lipsdf serve exited:\n{log.read_text()}")
        try:
            return httpx.get(f"{url}/healthz", timeout=1).status_code == 200 and len(serving_children(parent)) == 2
        except httpx.TransportError:
            return False

    try:
        wait_for(started, 90, "two serving processes")
        yield url, process, parent
    finally:
        if process.poll() is None:
            process.kill()
            for child in parent.children(recursive=True) if parent.is_running() else []:
                child.kill()


def test_threads_are_divided_among_the_processes():
    cores = _cpu_count()
    assert Settings(processes=1).query_threads == cores
    assert Settings(processes=2).query_threads == max(1, cores // 2)
    assert Settings(processes=64).query_threads == 1
    assert Settings(processes=2, query_threads=3).query_threads == 3
    environment = child_environment(Settings(processes=3, workers=2), {"port": 9000, "store": Path("/data")})
    assert environment["LIPSDF_PORT"] == "9000" and environment["LIPSDF_STORE"] == "/data"
    # the children start no fit workers and no processes of their own
    assert environment["LIPSDF_WORKERS"] == "0" and environment["LIPSDF_PROCESSES"] == "1"
    assert environment["LIPSDF_QUERY_THREADS"] == str(max(1, cores // 3))


def test_both_children_answer_and_each_scrape_counts_all_requests(server):
    url, _, parent = server
    first, second = serving_children(parent)
    rng = np.random.default_rng(5)
    before = value_requests_counted(url)
    answered = 0
    # a stopped child accepts no connection, so every request below goes to the other one
    for stopped, requests in ((second, 4), (first, 6)):
        stopped.send_signal(signal.SIGSTOP)
        try:
            for _ in range(requests):
                points = CENTER + SCALE * rng.uniform(-1.5, 1.5, size=(50, 3))
                np.testing.assert_allclose(value_on_new_connection(url, points), exact_distance(points),
                                           rtol=1e-5, atol=1e-5)
                answered += 1
            # this scrape is answered by the child that answered only this round's requests
            assert value_requests_counted(url) == before + answered
        finally:
            stopped.send_signal(signal.SIGCONT)


def test_every_child_warmed_the_model_before_serving(server):
    url, _, parent = server
    for stopped in serving_children(parent):
        stopped.send_signal(signal.SIGSTOP)
        try:
            response = httpx.get(f"{url}/v1/models/sphere/certificates", timeout=30)
        finally:
            stopped.send_signal(signal.SIGCONT)
        states = {name: state["state"] for name, state in response.json()["certificates"].items()}
        assert states == {"zero_set_cover": "ready", "far_field_bound": "ready", "far_field": "ready",
                          "far_field_shortcut": "ready", "contact_witnesses": "ready"}, states


def test_fit_workers_run_once_and_yield_to_every_child_s_queries(server):
    _, _, parent = server
    [worker] = fit_workers(parent)
    command = worker.cmdline()
    activity = Path(command[command.index("--query-activity-dir") + 1])
    children = serving_children(parent)
    assert all(child.environ()["LIPSDF_QUERY_ACTIVITY_DIR"] == str(activity) for child in children)
    # both children have answered queries (the first test): each publishes in the worker's directory
    assert {path.name for path in activity.iterdir()} == {f"{child.pid}.activity" for child in children}


def test_a_killed_child_is_replaced_while_the_other_answers(server):
    url, _, parent = server
    victim, survivor = serving_children(parent)
    victim.kill()
    points = CENTER + SCALE * np.random.default_rng(6).uniform(-1.2, 1.2, size=(20, 3))
    for _ in range(5):
        np.testing.assert_allclose(value_on_new_connection(url, points), exact_distance(points), rtol=1e-5, atol=1e-5)
    wait_for(lambda: len(serving_children(parent)) == 2 and survivor in serving_children(parent), 60,
             "the killed child's replacement")
    assert victim not in serving_children(parent)


def test_sigterm_stops_every_process_and_removes_the_metrics_directory(server):
    _, process, parent = server
    children = parent.children(recursive=True)
    metrics_directory = Path(serving_children(parent)[0].environ()["PROMETHEUS_MULTIPROC_DIR"])
    activity_directory = Path(serving_children(parent)[0].environ()["LIPSDF_QUERY_ACTIVITY_DIR"])
    assert metrics_directory.is_dir() and activity_directory.is_dir()
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=60) == 0
    gone, alive = psutil.wait_procs(children, timeout=30)
    assert not alive, [child.cmdline() for child in alive]
    assert not metrics_directory.exists() and not activity_directory.exists()
