"""Fit jobs run by real worker processes through a real server: stages, cancel, killed workers, two workers."""

from __future__ import annotations

import os
import re
import signal
import time
from pathlib import Path

import httpx
import pytest

from lipsdf.service.api import create_app
from lipsdf.service.config import Settings
from lipsdf.service.core.query_activity import WAITING_MESSAGE
from lipsdf.service.jobs import open_queue
from lipsdf.worker.fit import STAGES

from tests.jobs_fixtures import SLOW_OPTIONS, TINY_OPTIONS, job, sphere_ply, submit, wait_for, worker_process
from tests.service_fixtures import running_server

TERMINAL = {"succeeded", "failed", "cancelled"}


@pytest.fixture(scope="module")
def mesh() -> bytes:
    return sphere_ply()


@pytest.fixture(scope="module")
def embedded_app(tmp_path_factory):
    """A server with one embedded worker on a fresh store: (client, store, app)."""
    store = tmp_path_factory.mktemp("embedded") / "store"
    # fit_min_share 0: a fit waits as long as queries last, so the waiting test below does not depend on how fast
    # this machine runs (with the default 0.1 a fit held 18 s is owed a 2 s slice, and a tiny fit finishes in it)
    settings = Settings(store=store, query_threads=1, workers=1, job_poll_s=0.1, job_lease_s=5, fit_min_share=0.0)
    app = create_app(settings)
    with running_server(app) as url, httpx.Client(base_url=url, timeout=30) as client:
        yield client, store, app


@pytest.fixture
def embedded(embedded_app):
    client, store, _ = embedded_app
    return client, store


def _follow(client: httpx.Client, job_id: str, timeout: float) -> list[dict]:
    seen = []

    def finished():
        seen.append(job(client, job_id))
        return seen[-1]["state"] in TERMINAL

    wait_for(finished, timeout, interval=0.05, what=f"job {job_id} to finish")
    return seen


def test_a_job_follows_the_stages_to_a_queryable_model(embedded, mesh):
    client, store = embedded
    job_id = submit(client, mesh, TINY_OPTIONS, model_id="ball").json()["id"]
    seen = _follow(client, job_id, timeout=120)
    final = seen[-1]
    assert final["state"] == "succeeded", final
    progress = [body["progress"] for body in seen]
    assert progress == sorted(progress) and progress[-1] == 1.0, "progress never decreases"
    observed = list(dict.fromkeys(body["stage"] for body in seen if body["stage"]))
    assert all(body["stage"] for body in seen), "a job is always in some stage, queued included"
    stages = [stage for stage in observed if stage != "queued"]
    assert observed[: len(observed) - len(stages)] in ([], ["queued"]), observed
    assert stages == [stage for stage in STAGES if stage in stages], f"stages out of order: {observed}"
    assert {"training", "quality"} <= set(observed)
    messages = [body["message"] or "" for body in seen]
    assert not any(".tmp-" in message or str(store) in message for message in messages), "no internal paths"
    assert final["device"] == "cpu" and set(final["timings_s"]) == set(STAGES)
    assert final["started"] and final["finished"] and final["attempts"] == 1 and final["error"] is None

    manifest = client.get("/v1/models/ball").json()
    assert manifest["name"] == "ball" and manifest["fit"]["config"]["epochs"] == TINY_OPTIONS["epochs"]
    # Two epochs train a rough far field; the detail field makes the surface itself close.
    points = [[0, 0, 0], [3, 0, 0], [1, 0, 0]]
    distance = client.post("/v1/models/ball/value", json={"points": points}).json()["distance"]
    assert distance[0] < 0 < distance[1] and abs(distance[2]) < 0.05
    assert not list((store / ".jobs" / "uploads").iterdir()), "a finished job's mesh is removed"
    assert not list((store / ".jobs" / "staging").iterdir())


def _thread_niceness(pid: int) -> list[int]:
    """The niceness of each thread of process ``pid`` (field 19 of /proc/PID/task/TID/stat)."""
    values = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
        except FileNotFoundError:  # the thread ended while listed
            continue
        values.append(int(fields[16]))
    return values


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads thread niceness from Linux's /proc")
def test_the_embedded_worker_and_its_fit_threads_run_at_lower_priority(embedded_app, mesh):
    client, _, app = embedded_app
    # after a fit, so the worker holds the threads torch started for it
    state = _follow(client, submit(client, mesh, TINY_OPTIONS, model_id="niced").json()["id"], 240)[-1]["state"]
    assert state == "succeeded"
    [pid] = app.state.workers.pids()
    expected = os.getpriority(os.PRIO_PROCESS, 0) + Settings().worker_nice
    niceness = _thread_niceness(pid)
    assert len(niceness) > 1
    assert set(niceness) == {min(expected, 19)}


def test_cancel_a_running_job_stops_it_and_writes_nothing(embedded, mesh):
    client, store = embedded
    slow = submit(client, mesh, SLOW_OPTIONS, model_id="slow").json()["id"]
    wait_for(lambda: job(client, slow)["stage"] == "training", 60, what="the slow job to train")
    cancelled = client.delete(f"/v1/jobs/{slow}")
    cancelled_at = time.time()
    assert cancelled.status_code == 200 and cancelled.json()["state"] == "cancelled"
    # The worker fits one job at a time: the next job starts once the cancelled fit has stopped.
    follower = submit(client, mesh, TINY_OPTIONS, model_id="follower").json()["id"]
    wait_for(lambda: job(client, follower)["state"] == "running", 10, what="the worker to stop the cancelled fit")
    assert time.time() - cancelled_at < 6
    assert job(client, slow)["state"] == "cancelled"
    assert not (store / "slow").exists()
    assert not (store / ".jobs" / "staging" / f"{slow}-1").exists()
    assert client.delete(f"/v1/jobs/{follower}").status_code == 200


def test_a_dead_embedded_worker_is_restarted(embedded_app):
    _, _, app = embedded_app
    [pid] = app.state.workers.pids()
    os.kill(pid, signal.SIGKILL)
    restarted = wait_for(lambda: [p for p in app.state.workers.pids() if p != pid], 15, what="a new worker")
    assert len(restarted) == 1


def test_a_worker_stopped_with_sigterm_puts_its_job_back(tmp_path, mesh):
    store = tmp_path / "store"
    with running_server(create_app(Settings(store=store, query_threads=1, workers=0))) as url, \
            httpx.Client(base_url=url, timeout=30) as client:
        job_id = submit(client, mesh, SLOW_OPTIONS, model_id="later").json()["id"]
        with worker_process(store, tmp_path / "worker.log", worker_id="polite") as worker:
            wait_for(lambda: job(client, job_id)["stage"] == "training", 60, interval=0.05, what="training")
            worker.send_signal(signal.SIGTERM)
            assert worker.wait(timeout=15) == 0
        body = job(client, job_id)
        assert body["state"] == "queued" and body["attempts"] == 0 and "shut down" in body["message"]
        assert not (store / "later").exists()


def test_a_killed_worker_s_job_is_requeued_and_rerun_without_a_partial_model(tmp_path, mesh):
    store = tmp_path / "store"
    settings = Settings(store=store, query_threads=1, workers=0, job_max_attempts=3)
    options = {**TINY_OPTIONS, "epochs": 6}
    with running_server(create_app(settings)) as url, httpx.Client(base_url=url, timeout=30) as client:
        job_id = submit(client, mesh, options, model_id="phoenix").json()["id"]
        with worker_process(store, tmp_path / "first.log", lease_s=2.0, worker_id="first") as first:
            wait_for(lambda: job(client, job_id)["stage"] == "training", 60, interval=0.05, what="training")
            os.kill(first.pid, signal.SIGKILL)
            first.wait(timeout=10)
        requeued = wait_for(lambda: (body := job(client, job_id))["state"] == "queued" and body, 10,
                            what="the lease to expire")
        assert "worker first/0 stopped responding" in requeued["message"]
        assert not (store / "phoenix").exists() and client.get("/v1/models").json()["models"] == []
        with worker_process(store, tmp_path / "second.log", worker_id="second"):
            final = _follow(client, job_id, timeout=120)[-1]
        assert final["state"] == "succeeded" and final["attempts"] >= 2, final
        claims = [claim["worker_id"] for claim in open_queue(store).claims(job_id)]
        assert claims[0] == "first/0" and claims[-1] == "second/0"
        assert client.post("/v1/models/phoenix/value", json={"points": [[0, 0, 0]]}).status_code == 200


def test_two_workers_never_run_the_same_job(tmp_path, mesh):
    """Who ran what is the point here, so the jobs stop early: their region box holds no
    surface, which fails each fit after training (the quality report, the slow part of a
    tiny fit, is never reached) and exercises the failure path too."""
    store = tmp_path / "store"
    settings = Settings(store=store, query_threads=1, workers=0)
    options = {**TINY_OPTIONS, "epochs": 1, "region_box": [5, 5, 5, 6, 6, 6]}
    with running_server(create_app(settings)) as url, httpx.Client(base_url=url, timeout=30) as client:
        ids = [submit(client, mesh, options, model_id=f"m{i}").json()["id"] for i in range(6)]
        logs = [tmp_path / "a.log", tmp_path / "b.log"]
        with worker_process(store, logs[0], worker_id="a"), worker_process(store, logs[1], worker_id="b"):
            finals = [_follow(client, job_id, timeout=240)[-1] for job_id in ids]
        claimed = [re.findall(r"job (\w+) claimed", log.read_text()) for log in logs]
    for final in finals:
        assert final["state"] == "failed" and final["error"]["code"] == "fit_failed", final
        assert "region box" in final["error"]["message"] and final["attempts"] == 1
    assert sorted(claimed[0] + claimed[1]) == sorted(ids), "each job claimed once, by one worker"
    assert claimed[0] and claimed[1], "both workers took jobs"
    assert sorted(claim["job_id"] for claim in open_queue(store).claims()) == sorted(ids)
    assert {p.name for p in store.iterdir()} == {".jobs"}, "failed fits leave no model"


@pytest.mark.parametrize("log_format", ["json", "text"])
def test_the_worker_logs_in_the_servers_format(tmp_path, log_format):
    """One setting (LIPSDF_LOG_FORMAT) chooses the format of the server's and the worker's lines alike."""
    import json

    log = tmp_path / "worker.log"
    with worker_process(tmp_path / "store", log, worker_id="fmt", env={"LIPSDF_LOG_FORMAT": log_format}):
        wait_for(lambda: "serving store" in log.read_text(), 60, what="the worker's first line")
    lines = [line for line in log.read_text().splitlines() if line.strip()]
    assert any("stopped" in line for line in lines)
    if log_format == "json":
        records = [json.loads(line) for line in lines]
        assert all(record["logger"].startswith("lipsdf") and record["level"] for record in records)
        assert any("worker fmt: serving store" in record["message"] for record in records)
    else:
        assert not any(line.startswith("{") for line in lines)
        assert any(" INFO lipsdf.worker " in line and "worker fmt: serving store" in line for line in lines)


def test_an_embedded_fit_waits_while_the_server_answers_queries(embedded_app, mesh):
    client, store, app = embedded_app
    # one fit first, so the worker holds the fitting stack (a worker that has not imported it waits before that)
    warm = _follow(client, submit(client, mesh, TINY_OPTIONS, model_id="before-queries").json()["id"], 240)[-1]
    assert warm["state"] == "succeeded" and warm["waited_for_queries_s"] < 1.0
    with app.state.query_activity.active():  # a query in flight, as the routes hold it
        waiting = submit(client, mesh, TINY_OPTIONS, model_id="beside-queries").json()["id"]
        wait_for(lambda: job(client, waiting)["message"] == WAITING_MESSAGE, 30,
                 what="the fit to say it waits")
        time.sleep(2.0)
        held = job(client, waiting)
        assert held["state"] == "running" and held["stage"] == "loading", held
    final = _follow(client, waiting, 240)[-1]
    assert final["state"] == "succeeded", final
    assert final["waited_for_queries_s"] >= 2.0
    assert client.post("/v1/models/beside-queries/value", json={"points": [[0, 0, 0]]}).status_code == 200
