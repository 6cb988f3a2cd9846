"""The worker loop: claim a job with a lease, keep the lease alive with heartbeats that carry progress,
run it, and complete or fail it.

Heartbeats run on their own thread so a long training step never lets the lease lapse. A heartbeat
that answers `stop` (the job was cancelled) or that is refused (the lease was lost and the job went
back to the queue, perhaps to another worker) stops the job at the next batch, and nothing is
published. On shutdown the running job is handed back to the queue (`fail` with `retry`).
"""

from __future__ import annotations

import logging
import threading
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from expres.clients.sdk import APIError, ExpresError, MemoryClient
from expres.schemas.jobs import Job, JobProgress
from expres.services.policy.adaptation import AdaptationCancelled
from expres.services.policy.protocol import AdaptablePolicy
from expres.services.trainer.config import TrainerSettings
from expres.services.trainer.data import NoTrainingData
from expres.services.trainer.runner import run_job

logger = logging.getLogger("expres.trainer")


@dataclass
class WorkerStatus:
    state: str = "starting"  # starting, idle, running, stopped
    job_id: str | None = None
    progress: JobProgress = field(default_factory=JobProgress)
    jobs_succeeded: int = 0
    jobs_failed: int = 0
    jobs_abandoned: int = 0
    memory: str = "unknown: not contacted yet"


class JobReporter:
    """The running job's side of the heartbeats: progress and metrics to send, stop requests received."""

    def __init__(self, status: WorkerStatus, shutdown: threading.Event) -> None:
        self._status = status
        self._shutdown = shutdown
        self._lock = threading.Lock()
        self._metrics: dict[str, Any] = {}
        self.stop_reason: str | None = None
        self.wake = threading.Event()  # set: send a heartbeat now rather than at the next interval

    def stage(self, message: str, step: int = 0, total: int = 0) -> None:
        with self._lock:
            self._status.progress = JobProgress(step=step, total=total, message=message)

    def metrics(self, values: dict[str, Any], urgent: bool = False) -> None:
        with self._lock:
            self._metrics.update(values)
        if urgent:
            self.wake.set()

    def take(self) -> tuple[JobProgress, dict[str, Any]]:
        with self._lock:
            metrics, self._metrics = self._metrics, {}
            return self._status.progress, metrics

    def put_back(self, metrics: dict[str, Any]) -> None:
        with self._lock:
            self._metrics = {**metrics, **self._metrics}

    def stop(self, reason: str) -> None:
        self.stop_reason = self.stop_reason or reason

    def should_stop(self) -> bool:
        if self._shutdown.is_set():
            self.stop("worker shutting down")
        return self.stop_reason is not None


class TrainerWorker:
    def __init__(
        self,
        settings: TrainerSettings,
        policy: AdaptablePolicy,
        memory: MemoryClient,
        heartbeats: MemoryClient,
    ) -> None:
        self.settings = settings
        self.policy = policy
        self.memory = memory
        self.heartbeats = heartbeats  # its own connection: used from the heartbeat thread
        self.status = WorkerStatus()
        self._shutdown = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="trainer-worker", daemon=True)
        self.work_dir: Path = settings.trainer_dir / "work"

    def start(self) -> None:
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self._thread.start()

    def stop(self, timeout_s: float = 30.0) -> None:
        self._shutdown.set()
        self._thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _loop(self) -> None:
        if self.settings.torch_threads is not None:
            import torch

            # Per thread: jobs run here, not on the thread `expres serve trainer` configured.
            torch.set_num_threads(self.settings.torch_threads)
        self.status.state = "idle"
        while not self._shutdown.is_set():
            try:
                job = self.memory.claim_job(self.settings.worker_id, lease_s=self.settings.lease_s)
                self.status.memory = "ok"
            except ExpresError as exc:
                self.status.memory = f"unreachable: {str(exc).splitlines()[0]}"
                self._shutdown.wait(self.settings.poll_s)
                continue
            if job is None:
                self._shutdown.wait(self.settings.poll_s)
                continue
            self._run(job)
        self.status.state = "stopped"

    def _run(self, job: Job) -> None:
        worker_id = self.settings.worker_id
        self.status.state, self.status.job_id = "running", job.id
        logger.info(
            "job claimed", extra={"job_id": job.id, "attempt": job.attempts, "method": job.spec.method}
        )
        reporter = JobReporter(self.status, self._shutdown)
        done = threading.Event()
        beating = threading.Thread(target=self._heartbeat, args=(job.id, reporter, done), daemon=True)
        beating.start()
        try:
            outcome = run_job(
                self.policy, self.memory, job, reporter, self.work_dir, self.settings.adaptation_overrides
            )
        except AdaptationCancelled:
            self._stopped(job, reporter)
        except (NoTrainingData, ValueError) as exc:
            # Bad input (no data, invalid overrides, records of another shape): retrying cannot help.
            self._fail(job, f"{type(exc).__name__}: {exc}", retry=False)
        except Exception as exc:  # anything else may be transient (memory down): retry if attempts remain
            logger.exception("job failed", extra={"job_id": job.id})
            self._fail(job, f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=5)}", retry=True)
        else:
            self._end_heartbeats(reporter, done, beating)
            progress, pending = reporter.take()
            try:
                # The last progress (step = total) goes out first: completion carries no progress.
                self.memory.heartbeat(job.id, worker_id, progress=progress)
                self.memory.complete_job(
                    job.id, worker_id, result=outcome.result, metrics={**pending, **outcome.metrics}
                )
                self.status.jobs_succeeded += 1
            except APIError as exc:  # the lease was lost meanwhile: another worker owns the job now
                logger.warning("completion refused: %s", exc, extra={"job_id": job.id})
                self.status.jobs_abandoned += 1
        finally:
            self._end_heartbeats(reporter, done, beating)
            self.status.state, self.status.job_id = "idle", None

    @staticmethod
    def _end_heartbeats(reporter: JobReporter, done: threading.Event, beating: threading.Thread) -> None:
        done.set()
        reporter.wake.set()
        beating.join()

    def _stopped(self, job: Job, reporter: JobReporter) -> None:
        reason = reporter.stop_reason or "stopped"
        logger.info("job stopped: %s", reason, extra={"job_id": job.id})
        if reason == "worker shutting down":
            self._fail(job, "worker shut down mid-job; back in the queue", retry=True)
        else:
            self.status.jobs_abandoned += 1  # cancelled or lease lost: the queue already knows

    def _fail(self, job: Job, error: str, retry: bool) -> None:
        self.status.jobs_failed += 1
        try:
            self.memory.fail_job(job.id, self.settings.worker_id, error[:9000], retry=retry)
        except ExpresError as exc:
            logger.warning(
                "could not report the failure (the lease will expire): %s", exc, extra={"job_id": job.id}
            )

    def _heartbeat(self, job_id: str, reporter: JobReporter, done: threading.Event) -> None:
        interval = self.settings.heartbeat_s
        while True:
            reporter.wake.wait(interval)
            reporter.wake.clear()
            if done.is_set():
                return
            progress, metrics = reporter.take()
            try:
                answer = self.heartbeats.heartbeat(
                    job_id, self.settings.worker_id, progress=progress, metrics=metrics or None
                )
            except APIError as exc:  # 404/409: no longer this worker's job
                reporter.stop(f"lease lost: {exc.detail}")
                return
            except ExpresError as exc:  # memory unreachable: keep training, the lease may still hold
                reporter.put_back(metrics)
                logger.warning("heartbeat failed: %s", str(exc).splitlines()[0], extra={"job_id": job_id})
                continue
            if answer.stop:
                reporter.stop(f"job {answer.state}")
                return
