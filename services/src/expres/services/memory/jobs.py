"""The adaptation job queue: claims with a lease, heartbeats, completion, failure, cancellation.

A claim is one conditional UPDATE (`... WHERE id = ? AND state = 'queued'`), so two workers can never
hold the same job even from different processes. A running job whose lease runs out (the worker died)
is put back in the queue the next time anyone looks at the queue; after `max_attempts` claims it fails
instead, so a job that kills its worker cannot loop forever.
"""

from __future__ import annotations

import json
import secrets
import threading
import time
from datetime import datetime, timezone
from typing import TYPE_CHECKING, Any

from sqlalchemy import Connection, Engine, func, insert, select, update

from expres.schemas.common import SQLITE_INT_MAX, Page
from expres.schemas.defaults import DEFAULT_SITE
from expres.schemas.jobs import (
    FINISHED_JOB_STATES,
    AdaptationSpec,
    CompleteRequest,
    FailRequest,
    HeartbeatRequest,
    HeartbeatResponse,
    Job,
    JobCreate,
    JobProgress,
    JobState,
)
from expres.services.common.encoding import decimal
from expres.services.common.exceptions import ConflictError, InvalidInputError, NotFoundError
from expres.services.memory.db import JOB_CREATION_LOCK, jobs, lock_transaction

if TYPE_CHECKING:
    from expres.services.memory.store import ExperienceStore

_ACTIVE_STATES = ("queued", "running")


def _utc(timestamp: float) -> datetime:
    return datetime.fromtimestamp(timestamp, tz=timezone.utc)


def _utc_or_none(timestamp: float | None) -> datetime | None:
    return None if timestamp is None else _utc(timestamp)


def _job(row: Any) -> Job:
    return Job(
        id=row.id,
        state=row.state,
        spec=AdaptationSpec.model_validate_json(row.spec),
        progress=JobProgress.model_validate_json(row.progress),
        metrics=json.loads(row.metrics),
        result=None if row.result is None else json.loads(row.result),
        error=row.error,
        worker_id=row.worker_id,
        lease_expires_at=_utc_or_none(row.lease_expires_at),
        attempts=row.attempts,
        max_attempts=row.max_attempts,
        created_at=_utc(row.created_at),
        started_at=_utc_or_none(row.started_at),
        finished_at=_utc_or_none(row.finished_at),
        updated_at=_utc(row.updated_at),
    )


class JobQueue:
    def __init__(self, engine: Engine, default_max_attempts: int = 3, clock: Any = time.time) -> None:
        self.engine = engine
        self.default_max_attempts = default_max_attempts
        self.clock = clock  # injectable so tests can expire leases without sleeping
        self._lock = threading.Lock()

    # ---- helpers -------------------------------------------------------------------------------

    def _requeue_expired(self, connection: Connection, now: float) -> None:
        # Locked in id order, skipping rows another replica is requeueing: no deadlock between two
        # replicas doing this at once, and `attempts` is read under the row lock it is updated with.
        expired = list(
            connection.execute(
                select(jobs.c.id, jobs.c.attempts, jobs.c.max_attempts)
                .where(jobs.c.state == "running", jobs.c.lease_expires_at < now)
                .order_by(jobs.c.id)
                .with_for_update(skip_locked=True)
            )
        )
        for row in expired:
            if row.attempts >= row.max_attempts:
                values: dict[str, Any] = {
                    "state": "failed",
                    "error": f"lease expired {row.attempts} time(s): the worker stopped heartbeating",
                    "finished_at": now,
                }
            else:
                values = {"state": "queued"}
            # Still expired: another replica may have requeued it and a trainer claimed it since.
            connection.execute(
                update(jobs)
                .where(jobs.c.id == row.id, jobs.c.state == "running", jobs.c.lease_expires_at < now)
                .values(worker_id=None, lease_expires_at=None, updated_at=now, **values)
            )

    def _row(self, connection: Connection, job_id: str, for_update: bool = False) -> Any:
        """`for_update`: the row stays locked until the transaction ends (PostgreSQL, where another
        replica could otherwise update it between this read and our write; SQLite ignores it)."""
        query = select(jobs).where(jobs.c.id == job_id)
        row = connection.execute(query.with_for_update() if for_update else query).one_or_none()
        if row is None:
            raise unknown_job(job_id)
        return row

    def _held_row(self, connection: Connection, job_id: str, worker_id: str) -> Any:
        """The job's row if `worker_id` holds its lease; a ConflictError saying why not otherwise."""
        row = self._row(connection, job_id, for_update=True)
        if row.state == "cancelled":
            raise ConflictError(f"job {job_id} was cancelled; stop working on it")
        if row.state != "running" or row.worker_id != worker_id:
            holder = f"held by {row.worker_id!r}" if row.state == "running" else f"is {row.state}"
            raise ConflictError(
                f"worker_id: {worker_id!r} does not hold the lease of job {job_id} (it {holder})"
            )
        return row

    # ---- API -----------------------------------------------------------------------------------

    def create(self, request: JobCreate) -> Job:
        now = self.clock()
        with self._lock, self.engine.begin() as connection:
            self._requeue_expired(connection, now)
            if request.exclusive:
                lock_transaction(connection, JOB_CREATION_LOCK)  # two replicas: one check at a time
                busy = connection.execute(select(jobs.c.id).where(jobs.c.state.in_(_ACTIVE_STATES))).scalar()
                if busy is not None:
                    raise ConflictError(f"job {busy} is already queued or running (exclusive=true)")
            job_id = secrets.token_hex(8)
            connection.execute(
                insert(jobs).values(
                    id=job_id,
                    state="queued",
                    spec=request.spec.model_dump_json(),
                    site=request.spec.site or DEFAULT_SITE,  # where the trainer takes a job without one
                    progress=JobProgress().model_dump_json(),
                    metrics="{}",
                    attempts=0,
                    max_attempts=request.max_attempts or self.default_max_attempts,
                    created_at=now,
                    updated_at=now,
                )
            )
            return _job(self._row(connection, job_id))

    def get(self, job_id: str) -> Job:
        with self._lock, self.engine.begin() as connection:
            self._requeue_expired(connection, self.clock())
            return _job(self._row(connection, job_id))

    def list(
        self,
        state: JobState | None = None,
        limit: int = 50,
        cursor: str | None = None,
        site: str | None = None,
    ) -> Page[Job]:
        """Newest first, of one site when `site` is given; `cursor` is the next_cursor of the previous page."""
        offset = 0
        if cursor is not None:
            position = decimal(cursor)
            if position is None or position > SQLITE_INT_MAX:  # SQLite's OFFSET is a 64-bit integer
                raise InvalidInputError("cursor", "expected the next_cursor of a previous page")
            offset = position
        with self._lock, self.engine.begin() as connection:
            self._requeue_expired(connection, self.clock())
            query = select(jobs)
            count = select(func.count()).select_from(jobs)
            if state is not None:
                query, count = query.where(jobs.c.state == state), count.where(jobs.c.state == state)
            if site is not None:
                query, count = query.where(jobs.c.site == site), count.where(jobs.c.site == site)
            total = connection.execute(count).scalar_one()
            rows = list(
                connection.execute(
                    query.order_by(jobs.c.created_at.desc(), jobs.c.id).offset(offset).limit(limit + 1)
                )
            )
        items = [_job(row) for row in rows[:limit]]
        return Page[Job](
            items=items, next_cursor=str(offset + limit) if len(rows) > limit else None, total=total
        )

    def claim(self, worker_id: str, lease_s: float) -> Job | None:
        """The oldest queued job, now running under `worker_id`'s lease; None when the queue is empty."""
        now = self.clock()
        with self._lock, self.engine.begin() as connection:
            self._requeue_expired(connection, now)
            # SKIP LOCKED: trainers racing on PostgreSQL each take a different job instead of queueing
            # behind one another's row lock; the conditional UPDATE below is what makes a claim unique.
            candidates = connection.execute(
                select(jobs.c.id)
                .where(jobs.c.state == "queued")
                .order_by(jobs.c.created_at, jobs.c.id)
                .limit(8)
                .with_for_update(skip_locked=True)
            ).scalars()
            for job_id in list(candidates):
                claimed = connection.execute(
                    update(jobs)
                    .where(jobs.c.id == job_id, jobs.c.state == "queued")
                    .values(
                        state="running",
                        worker_id=worker_id,
                        lease_s=lease_s,
                        lease_expires_at=now + lease_s,
                        attempts=jobs.c.attempts + 1,
                        started_at=func.coalesce(jobs.c.started_at, now),
                        updated_at=now,
                    )
                )
                if claimed.rowcount == 1:
                    return _job(self._row(connection, job_id))
        return None

    def heartbeat(self, job_id: str, request: HeartbeatRequest) -> HeartbeatResponse:
        """Renews the lease and records progress; `stop` is true once the job is cancelled."""
        now = self.clock()
        with self._lock, self.engine.begin() as connection:
            self._requeue_expired(connection, now)
            row = self._row(connection, job_id, for_update=True)
            if row.state == "cancelled":
                return HeartbeatResponse(state="cancelled", stop=True, lease_expires_at=None)
            row = self._held_row(connection, job_id, request.worker_id)
            lease_s = request.lease_s or row.lease_s
            values: dict[str, Any] = {
                "lease_expires_at": now + lease_s,
                "lease_s": lease_s,
                "updated_at": now,
            }
            if request.progress is not None:
                values["progress"] = request.progress.model_dump_json()
            if request.metrics:
                values["metrics"] = json.dumps({**json.loads(row.metrics), **request.metrics})
            connection.execute(update(jobs).where(jobs.c.id == job_id).values(**values))
            return HeartbeatResponse(state="running", stop=False, lease_expires_at=_utc(now + lease_s))

    def complete(self, job_id: str, request: CompleteRequest) -> Job:
        now = self.clock()
        with self._lock, self.engine.begin() as connection:
            self._requeue_expired(connection, now)
            row = self._held_row(connection, job_id, request.worker_id)
            progress = JobProgress.model_validate_json(row.progress)
            if progress.total:
                progress.step = progress.total
            connection.execute(
                update(jobs)
                .where(jobs.c.id == job_id)
                .values(
                    state="succeeded",
                    result=json.dumps(request.result),
                    metrics=json.dumps({**json.loads(row.metrics), **request.metrics}),
                    progress=progress.model_dump_json(),
                    lease_expires_at=None,
                    finished_at=now,
                    updated_at=now,
                )
            )
            return _job(self._row(connection, job_id))

    def fail(self, job_id: str, request: FailRequest) -> Job:
        now = self.clock()
        with self._lock, self.engine.begin() as connection:
            self._requeue_expired(connection, now)
            row = self._held_row(connection, job_id, request.worker_id)
            retry = request.retry and row.attempts < row.max_attempts
            connection.execute(
                update(jobs)
                .where(jobs.c.id == job_id)
                .values(
                    state="queued" if retry else "failed",
                    error=request.error,
                    metrics=json.dumps({**json.loads(row.metrics), **request.metrics}),
                    worker_id=None,
                    lease_expires_at=None,
                    finished_at=None if retry else now,
                    updated_at=now,
                )
            )
            return _job(self._row(connection, job_id))

    def cancel(self, job_id: str) -> Job:
        """Queued or running -> cancelled (a running worker learns it from its next heartbeat)."""
        now = self.clock()
        with self._lock, self.engine.begin() as connection:
            self._requeue_expired(connection, now)
            row = self._row(connection, job_id, for_update=True)
            if row.state in FINISHED_JOB_STATES - {"cancelled"}:
                raise ConflictError(
                    f"job {job_id} already {row.state}; only queued or running jobs can be cancelled"
                )
            if row.state != "cancelled":
                connection.execute(
                    update(jobs)
                    .where(jobs.c.id == job_id)
                    .values(state="cancelled", lease_expires_at=None, finished_at=now, updated_at=now)
                )
            return _job(self._row(connection, job_id))


def unknown_job(job_id: str) -> NotFoundError:
    """The 404 of a job id that names nothing, also what a caller is told of a job it may not see."""
    return NotFoundError(f"job {job_id!r} not found")


def with_site(request: JobCreate, store: ExperienceStore) -> JobCreate:
    """Every job adapts for one site: the one named, or the one its anchors (the given episodes, else the
    current cycle's data) come from. Anchors from several sites with none named are refused."""
    spec = request.spec
    if spec.site is not None:
        return request
    domains = store.domains(spec.episode_ids, None if spec.episode_ids else store.cycle)
    if len(domains) > 1:
        raise InvalidInputError(
            "spec.site",
            f"the anchors span several sites ({', '.join(domains)}): name the one this job adapts for",
        )
    if not domains:
        return request  # nothing to adapt on: the trainer fails the job with its own message
    return request.model_copy(update={"spec": spec.model_copy(update={"site": domains[0]})})
