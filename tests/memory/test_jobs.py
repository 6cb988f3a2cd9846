"""The job queue: leases, heartbeats, expiry re-queue, no double claims, cancellation, failure."""

from __future__ import annotations

import threading

import pytest

from expres.schemas.jobs import CompleteRequest, FailRequest, HeartbeatRequest, JobCreate, JobProgress
from expres.services.common.exceptions import ConflictError, NotFoundError
from expres.services.memory.jobs import JobQueue


class FakeClock:
    def __init__(self) -> None:
        self.now = 1_000_000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def queue(make_engine, clock) -> JobQueue:
    return JobQueue(make_engine("jobs.sqlite3"), default_max_attempts=2, clock=clock)


def test_lifecycle_queued_running_succeeded(queue):
    job = queue.create(JobCreate())
    assert job.state == "queued" and job.spec.method == "full"
    claimed = queue.claim("worker-a", lease_s=30)
    assert claimed.id == job.id and claimed.state == "running" and claimed.attempts == 1
    beat = queue.heartbeat(
        job.id,
        HeartbeatRequest(worker_id="worker-a", progress=JobProgress(step=3, total=10), metrics={"loss": 0.5}),
    )
    assert beat.stop is False
    assert queue.get(job.id).progress.step == 3
    done = queue.complete(
        job.id, CompleteRequest(worker_id="worker-a", result={"adapter_id": "x"}, metrics={"wall_s": 4.0})
    )
    assert done.state == "succeeded" and done.result == {"adapter_id": "x"}
    assert done.metrics == {"loss": 0.5, "wall_s": 4.0} and done.progress.step == 10
    assert queue.claim("worker-b", 30) is None


def test_jobs_are_claimed_oldest_first(queue, clock):
    first = queue.create(JobCreate())
    clock.now += 1
    queue.create(JobCreate())
    assert queue.claim("w", 10).id == first.id


def test_an_expired_lease_requeues_the_job_for_another_worker(queue, clock):
    job = queue.create(JobCreate())
    queue.claim("worker-a", lease_s=10)
    clock.now += 5
    queue.heartbeat(job.id, HeartbeatRequest(worker_id="worker-a"))  # renewed: lasts until +15
    clock.now += 9
    assert queue.claim("worker-b", 10) is None
    clock.now += 2
    assert queue.get(job.id).state == "queued"
    again = queue.claim("worker-b", 10)
    assert again.id == job.id and again.worker_id == "worker-b" and again.attempts == 2
    with pytest.raises(ConflictError, match="does not hold the lease"):
        queue.heartbeat(job.id, HeartbeatRequest(worker_id="worker-a"))
    with pytest.raises(ConflictError):
        queue.complete(job.id, CompleteRequest(worker_id="worker-a"))


def test_a_job_that_keeps_losing_its_worker_fails(queue, clock):
    job = queue.create(JobCreate())
    for _ in range(2):
        queue.claim("w", 1)
        clock.now += 2
    failed = queue.get(job.id)
    assert failed.state == "failed" and "lease expired 2" in failed.error


def test_two_workers_never_get_the_same_job(make_engine):
    queue = JobQueue(make_engine("race.sqlite3"))
    for _ in range(10):
        queue.create(JobCreate())
    claimed: list[str] = []
    barrier = threading.Barrier(4)

    def work(name: str) -> None:
        barrier.wait()
        while (job := queue.claim(name, 60)) is not None:
            claimed.append(job.id)

    threads = [threading.Thread(target=work, args=(f"w{i}",)) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert len(claimed) == 10 and len(set(claimed)) == 10


def test_cancel_tells_the_worker_to_stop(queue):
    job = queue.create(JobCreate())
    queue.claim("w", 30)
    assert queue.cancel(job.id).state == "cancelled"
    beat = queue.heartbeat(job.id, HeartbeatRequest(worker_id="w"))
    assert beat.stop is True and beat.state == "cancelled"
    with pytest.raises(ConflictError, match="cancelled"):
        queue.complete(job.id, CompleteRequest(worker_id="w"))
    assert queue.cancel(job.id).state == "cancelled"  # idempotent


def test_finished_jobs_cannot_be_cancelled(queue):
    job = queue.create(JobCreate())
    queue.claim("w", 30)
    queue.complete(job.id, CompleteRequest(worker_id="w"))
    with pytest.raises(ConflictError, match="succeeded"):
        queue.cancel(job.id)


def test_fail_with_and_without_retry(queue):
    job = queue.create(JobCreate())
    queue.claim("w", 30)
    retried = queue.fail(job.id, FailRequest(worker_id="w", error="CUDA OOM", retry=True))
    assert retried.state == "queued" and retried.error == "CUDA OOM"
    queue.claim("w", 30)
    final = queue.fail(job.id, FailRequest(worker_id="w", error="again", retry=True))
    assert final.state == "failed"  # attempts exhausted (max 2)


def test_exclusive_creation_refuses_a_second_active_job(queue):
    first = queue.create(JobCreate(exclusive=True))
    with pytest.raises(ConflictError, match=first.id):
        queue.create(JobCreate(exclusive=True))
    queue.cancel(first.id)
    assert queue.create(JobCreate(exclusive=True)).state == "queued"


def test_listing_and_unknown_ids(queue, clock):
    ids = []
    for _ in range(5):
        ids.append(queue.create(JobCreate()).id)
        clock.now += 1
    page = queue.list(limit=2)
    assert [j.id for j in page.items] == ids[::-1][:2] and page.total == 5
    assert [j.id for j in queue.list(limit=10, cursor=page.next_cursor).items] == ids[::-1][2:]
    assert queue.list(state="running").total == 0
    with pytest.raises(NotFoundError):
        queue.get("nope")
