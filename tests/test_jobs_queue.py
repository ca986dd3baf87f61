"""The SQLite job queue on its own: submissions, claims, leases, retries, cancel, persistence."""

from __future__ import annotations

import multiprocessing

import pytest

from lipsdf.service.core.errors import JobConflict, JobNotFound, QueueFull
from lipsdf.service.jobs import SQLiteJobQueue
from lipsdf.service.jobs.model import ERROR_WORKER_LOST

from tests.jobs_fixtures import spec


class Clock:
    def __init__(self):
        self.now = 1_000_000.0

    def __call__(self):
        return self.now


@pytest.fixture
def clock():
    return Clock()


@pytest.fixture
def queue(tmp_path, clock):
    return SQLiteJobQueue(tmp_path / ".jobs" / "jobs.sqlite3", clock=clock)


def test_an_unused_queue_reads_empty_and_writes_nothing(tmp_path):
    queue = SQLiteJobQueue(tmp_path / ".jobs" / "jobs.sqlite3")
    assert queue.list() == [] and queue.claim("w", 10) is None and queue.requeue_expired() == []
    with pytest.raises(JobNotFound):
        queue.get("nope")
    assert not (tmp_path / ".jobs").exists()


def test_jobs_are_listed_newest_first_and_filtered_by_state(queue):
    first, _ = queue.submit(spec("a"))
    second, _ = queue.submit(spec("b"))
    assert [job.id for job in queue.list()] == [second.id, first.id]
    queue.claim("w", 10)
    assert [job.id for job in queue.list("running")] == [first.id]
    assert [job.id for job in queue.list("queued")] == [second.id]
    assert queue.counts()["queued"] == 1 and queue.counts()["running"] == 1
    with pytest.raises(ValueError):
        queue.list("bogus")


def test_an_idempotency_key_returns_the_same_job_and_refuses_a_different_request(queue):
    job, created = queue.submit(spec("a", fingerprint="x"), idempotency_key="k1")
    again, created_again = queue.submit(spec("a", fingerprint="x"), idempotency_key="k1")
    assert created and not created_again and again.id == job.id and len(queue.list()) == 1
    with pytest.raises(JobConflict, match="Idempotency-Key"):
        queue.submit(spec("b", fingerprint="y"), idempotency_key="k1")


def test_a_full_queue_refuses_with_a_retry_delay(queue):
    queue.submit(spec("a"), max_queued=2)
    queue.submit(spec("b"), max_queued=2)
    with pytest.raises(QueueFull) as refused:
        queue.submit(spec("c"), max_queued=2)
    assert refused.value.retry_after_s >= 1
    queue.claim("w", 10)  # running jobs do not count as waiting
    queue.submit(spec("c"), max_queued=2)


def test_claims_take_the_oldest_job_and_progress_never_decreases(queue):
    first, _ = queue.submit(spec("a"))
    queue.submit(spec("b"))
    job, lease = queue.claim("w", 10)
    assert job.id == first.id and job.state == "running" and lease.attempt == 1 and job.started is not None
    # claimed, before the worker's first report: in the first stage, never in none
    assert job.stage == "loading" and queue.get(job.id).to_json()["stage"] == "loading"
    assert queue.update_progress(lease, 10, "training", 0.5, "epoch 1", {"device": "cpu"})
    assert queue.update_progress(lease, 10, "training", 0.3, "late report")
    current = queue.get(job.id)
    assert current.progress == 0.5 and current.message == "late report" and current.details == {"device": "cpu"}
    assert queue.begin_install(lease) and queue.complete(lease, {"timings_s": {"training": 1.0}})
    done = queue.get(job.id)
    assert done.state == "succeeded" and done.progress == 1.0 and done.finished is not None
    assert done.details == {"device": "cpu", "timings_s": {"training": 1.0}}
    assert not queue.heartbeat(lease, 10), "a finished job's lease is gone"


def test_an_expired_lease_is_requeued_then_failed_at_the_retry_cap(queue, clock):
    job, _ = queue.submit(spec("a", max_attempts=2))
    _, lease = queue.claim("w1", 10)
    queue.update_progress(lease, 10, "training", 0.4, "epoch 1")
    clock.now += 5
    assert queue.heartbeat(lease, 10)
    clock.now += 11
    assert queue.requeue_expired() == [job.id]
    requeued = queue.get(job.id)
    assert requeued.state == "queued" and requeued.attempts == 1 and "stopped responding" in requeued.message
    assert requeued.progress == 0.4, "progress is kept across attempts"
    assert not queue.update_progress(lease, 10, "training", 0.5, "stale worker"), "the dead worker's lease is void"
    _, lease2 = queue.claim("w2", 10)
    assert lease2.attempt == 2
    clock.now += 11
    assert queue.claim("w3", 10) is None  # the claim reaps the expired job first: it is out of attempts
    failed = queue.get(job.id)
    assert failed.state == "failed" and failed.error["code"] == ERROR_WORKER_LOST and failed.finished is not None
    assert "2 of 2" in failed.error["message"]
    assert [c["worker_id"] for c in queue.claims(job.id)] == ["w1", "w2"]


def test_release_gives_the_attempt_back(queue):
    job, _ = queue.submit(spec("a", max_attempts=1))
    _, lease = queue.claim("w", 10)
    assert queue.release(lease, "worker shut down")
    assert queue.get(job.id).state == "queued" and queue.get(job.id).attempts == 0
    _, again = queue.claim("w", 10)
    assert again.attempt == 1


def test_cancel(queue):
    waiting, _ = queue.submit(spec("a"))
    cancelled = queue.cancel(waiting.id)
    assert cancelled.state == "cancelled" and cancelled.finished is not None
    assert queue.cancel(waiting.id).state == "cancelled", "cancelling twice is harmless"
    assert queue.claim("w", 10) is None, "a cancelled job never starts"

    running, _ = queue.submit(spec("b"))
    _, lease = queue.claim("w", 10)
    assert queue.cancel(running.id).state == "cancelled"
    assert not queue.heartbeat(lease, 10) and not queue.begin_install(lease) and not queue.complete(lease)
    assert queue.get(running.id).state == "cancelled"

    installing, _ = queue.submit(spec("c"))
    _, lease = queue.claim("w", 10)
    assert queue.begin_install(lease)
    with pytest.raises(JobConflict, match="installing"):
        queue.cancel(installing.id)
    queue.complete(lease)
    with pytest.raises(JobConflict, match="succeeded"):
        queue.cancel(installing.id)
    with pytest.raises(JobNotFound):
        queue.cancel("nope")


def test_jobs_survive_reopening(tmp_path):
    path = tmp_path / ".jobs" / "jobs.sqlite3"
    job, _ = SQLiteJobQueue(path).submit(spec("a"), idempotency_key="k")
    reopened = SQLiteJobQueue(path)
    assert reopened.get(job.id).state == "queued"
    assert reopened.submit(spec("a"), idempotency_key="k")[0].id == job.id


def _claim_all(path: str, worker_id: str, start, results) -> None:
    queue = SQLiteJobQueue(path)
    start.wait()
    claimed = []
    while (got := queue.claim(worker_id, 60)) is not None:
        claimed.append(got[0].id)
    results.put((worker_id, claimed))


def test_concurrent_claims_from_processes_hand_each_job_out_once(tmp_path):
    path = tmp_path / ".jobs" / "jobs.sqlite3"
    queue = SQLiteJobQueue(path)
    submitted = {queue.submit(spec(f"m{i}"))[0].id for i in range(60)}
    context = multiprocessing.get_context("spawn")
    start, results = context.Event(), context.Queue()
    processes = [context.Process(target=_claim_all, args=(str(path), f"w{i}", start, results)) for i in range(4)]
    for process in processes:
        process.start()
    start.set()
    claimed = [results.get(timeout=60) for _ in processes]
    for process in processes:
        process.join(timeout=30)
    every = [job_id for _, jobs in claimed for job_id in jobs]
    assert sorted(every) == sorted(submitted), "each job claimed exactly once"
    assert len(queue.claims()) == 60
