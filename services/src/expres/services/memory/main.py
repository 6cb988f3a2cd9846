"""The memory service app: `create_app(settings)`; heavy state (SQLite, indexes) loads in `lifespan`."""

from __future__ import annotations

import errno
import time
from collections.abc import AsyncIterator, Callable, Mapping
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from prometheus_client import Gauge
from sqlalchemy.exc import IntegrityError, OperationalError
from starlette.concurrency import run_in_threadpool

from expres.schemas.auth import Principal
from expres.schemas.memory import BufferName
from expres.services.common.app import DEGRADED, create_service_app
from expres.services.common.audit import AuditSink
from expres.services.common.auth import Caller, KeyResolver
from expres.services.common.errors import error_response
from expres.services.common.exceptions import StorageFullError, UnavailableError
from expres.services.memory.access import AuditLog, KeyStore
from expres.services.memory.adapter_registry import AdapterRegistry
from expres.services.memory.api.routes import access, adapters, cycles, experiences, jobs, retrieval
from expres.services.memory.config import MemorySettings
from expres.services.memory.jobs import JobQueue
from expres.services.memory.store import BUFFERS, ExperienceStore

SERVICE = "memory"
VERSION = "0.1.0"

DESCRIPTION = """
Stores experiences (unit-norm frame embeddings of a frozen encoder, with instruction tokens, action
chunks and the episode's outcome) in SQLite, keeps the paper's success and failure buffers (FIFO,
archived on eviction), retrieves similar experiences and builds the retrieval-augmented batches of
ExpReS (paper sections 4.1-4.3). It also holds the adaptation job queue, the adapter registry, the API
keys and the audit trail.
"""


def _open_state(app: FastAPI, settings: MemorySettings) -> None:
    store = ExperienceStore.open(settings)
    app.state.change_feed = None
    if store.replicated:
        from expres.services.memory.replication import ChangeFeed  # psycopg: only with PostgreSQL

        app.state.change_feed = ChangeFeed(store, settings.replication_poll_s).start()
    app.state.store = store
    app.state.jobs = JobQueue(store.engine, default_max_attempts=settings.job_max_attempts)
    app.state.adapters = AdapterRegistry(store.engine, settings.memory_dir / "adapters")
    app.state.keys = KeyStore(store.engine)
    for name, key in settings.service_keys.items():
        try:
            app.state.keys.provision(name, "service", key.get_secret_value())
        except IntegrityError:  # a replica starting beside this one stored it first: now it is there
            app.state.keys.provision(name, "service", key.get_secret_value())
    app.state.audit = AuditLog(store.engine, SERVICE)


def _buffer_size_reader(app: FastAPI, buffer: BufferName) -> Callable[[], float]:
    def read() -> float:
        store = app.state.store
        return float(store.buffer_size(buffer)) if store is not None else 0.0

    return read


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: MemorySettings = app.state.settings
    # Rebuilding the indexes from SQLite can take seconds for large buffers: off the event loop.
    await run_in_threadpool(_open_state, app, settings)
    try:
        yield
    finally:
        store: ExperienceStore = app.state.store
        if app.state.change_feed is not None:
            app.state.change_feed.stop()
        app.state.store = app.state.jobs = app.state.adapters = app.state.change_feed = None
        store.close()


async def _on_storage_error(_: Request, exc: Exception) -> JSONResponse:
    """SQLite's "database or disk is full", PostgreSQL's disk_full (SQLSTATE 53100) and a file write's
    ENOSPC: 507 (the transaction was rolled back, what was stored before is intact, writes succeed
    again once space returns). Any other operational error of the database (a lock held too long,
    PostgreSQL restarting) is transient: 503 with Retry-After."""
    text = str(exc).lower()
    sqlstate = getattr(getattr(exc, "orig", None), "sqlstate", None)
    full = (
        (isinstance(exc, OSError) and exc.errno == errno.ENOSPC)
        or "disk is full" in text
        or sqlstate == "53100"
    )
    if full:
        refused = StorageFullError("the memory service's storage is full: nothing was stored")
        return error_response(refused.status_code, refused.detail)
    if isinstance(exc, OperationalError):
        return error_response(
            503, "the database is busy or unreachable: nothing was stored", headers={"Retry-After": "1"}
        )
    raise exc


def _readiness(app: FastAPI) -> Mapping[str, str]:
    store: ExperienceStore | None = getattr(app.state, "store", None)
    checks = {"store": "ok" if store is not None else "loading"}
    if store is not None and store.replicated:
        # How far behind the shared database this replica's indexes may be, in time: the change feed
        # catches up at least every poll, so an older last catch-up means the feed is not keeping up
        # or the database is unreachable. From memory: a readiness probe never waits on the database.
        settings: MemorySettings = app.state.settings
        age = time.time() - store.last_catch_up
        limit = 3 * settings.replication_poll_s + 2.0
        checks["replication"] = (
            "ok"
            if age <= limit
            else f"{DEGRADED}: last caught up with the database {age:.1f} s ago (applied change "
            f"{store.applied_seq}); the change feed is behind or the database unreachable"
        )
    return checks


def _key_resolver(app_ref: list[FastAPI]) -> KeyResolver:
    async def resolve(key: str) -> Principal | None:
        keys: KeyStore | None = getattr(app_ref[0].state, "keys", None)
        if keys is None:
            raise UnavailableError("the memory service is still starting (keys not loaded)")
        return await run_in_threadpool(keys.principal, key)

    return resolve


def _audit_sink(app_ref: list[FastAPI]) -> AuditSink:
    async def record(
        caller: Caller | None, method: str, path: str, status: int, request_id: str | None
    ) -> None:
        audit: AuditLog | None = getattr(app_ref[0].state, "audit", None)
        if audit is None:
            return  # answered before the store opened: a 503, nothing changed
        name, role, via = (
            (caller.name, caller.role, caller.via) if caller else ("(no valid key)", "none", None)
        )
        await run_in_threadpool(audit.record, name, role, via, method, path, status, request_id)

    return record


def create_app(settings: MemorySettings | None = None) -> FastAPI:
    settings = settings or MemorySettings()
    app_ref: list[FastAPI] = []  # the resolver and the sink read the state of the app built below
    app = create_service_app(
        service=SERVICE,
        version=VERSION,
        settings=settings,
        routers=[
            experiences.router,
            retrieval.router,
            cycles.router,
            jobs.router,
            adapters.router,
            access.router,
        ],
        key_resolver=_key_resolver(app_ref),
        audit_sink=_audit_sink(app_ref),
        lifespan=lifespan,
        readiness=_readiness,
        description=DESCRIPTION,
        body_limit_overrides={
            "/v1/adapters": settings.max_adapter_bytes,
            "/v1/experiences": settings.max_experience_bytes,
        },
    )
    app_ref.append(app)
    app.add_exception_handler(OperationalError, _on_storage_error)
    app.add_exception_handler(OSError, _on_storage_error)
    # Registered with the app, not in the lifespan: a second start of the same app (a restarted test
    # client) would register it twice. The readers see 0 while no store is open.
    buffer_gauge = Gauge(
        "expres_memory_buffer_experiences",
        "Experiences in each buffer.",
        ["buffer"],
        registry=app.state.metrics.registry,
    )
    for buffer in BUFFERS:
        buffer_gauge.labels(buffer).set_function(_buffer_size_reader(app, buffer))
    return app
