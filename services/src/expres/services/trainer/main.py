"""The trainer worker process: a small health server (`/healthz`, `/readyz`, `/v1/worker`) and the
worker loop on its own thread. The policy loads in `lifespan`, never at import."""

from __future__ import annotations

from collections.abc import AsyncIterator, Mapping
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from starlette.concurrency import run_in_threadpool

from expres.clients.sdk import MemoryClient
from expres.schemas.auth import Principal
from expres.schemas.inference import AdaptationProgress, TrainerStatus
from expres.services.common.app import create_service_app
from expres.services.common.auth import admits
from expres.services.common.exceptions import UnavailableError
from expres.services.common.key_directory import Introspect, memory_key_resolver
from expres.services.common.routing import api_router
from expres.services.policy.embedded import EmbeddedPolicy
from expres.services.policy.protocol import AdaptablePolicy
from expres.services.trainer.config import TrainerSettings
from expres.services.trainer.worker import TrainerWorker

SERVICE = "trainer"
VERSION = "0.1.0"
DESCRIPTION = """
Claims adaptation jobs from the memory service's queue (lease + heartbeats), runs Algorithm 1 of ExpReS
on stored embeddings (fresh LoRA, retrieval-augmented batches, L_BC + 0.3 L_THCL), gates the adapter
against forgetting on held-out successes, publishes it to the adapter registry and advances the cycle.
"""

router = api_router(tags=["worker"])


@router.get("/v1/worker", response_model=TrainerStatus, summary="What the worker is doing.")
@admits("operator", "service")
async def worker_status(request: Request) -> TrainerStatus:
    worker: TrainerWorker | None = getattr(request.app.state, "worker", None)
    if worker is None:
        raise UnavailableError("the trainer is still loading its policy")
    status = worker.status
    progress = status.progress
    return TrainerStatus(
        worker_id=worker.settings.worker_id,
        state=status.state,
        job_id=status.job_id,
        progress=AdaptationProgress(
            step=progress.step,
            total=progress.total,
            fraction=progress.step / progress.total if progress.total else None,
            message=progress.message,
        ),
        jobs_succeeded=status.jobs_succeeded,
        jobs_failed=status.jobs_failed,
        jobs_abandoned=status.jobs_abandoned,
        memory=status.memory,
        checkpoint_id=worker.policy.checkpoint_id,
    )


def _load_policy(settings: TrainerSettings) -> EmbeddedPolicy:
    from expres.services.policy.embedded import load_policy

    return load_policy(settings.checkpoint, device=settings.device)


def _memory_client(settings: TrainerSettings) -> MemoryClient:
    return MemoryClient(
        settings.memory_url, api_key=settings.memory_key_value(), timeout=settings.memory_timeout_s
    )


def _introspect(client: MemoryClient) -> Introspect:
    async def introspect(key: str) -> Principal | None:
        return (await run_in_threadpool(client.introspect_key, key)).principal

    return introspect


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: TrainerSettings = app.state.settings
    policy: AdaptablePolicy = app.state.policy or await run_in_threadpool(_load_policy, settings)
    memory = app.state.memory_client or _memory_client(settings)
    heartbeats = app.state.heartbeat_client or _memory_client(settings)
    worker = TrainerWorker(settings, policy, memory, heartbeats)
    worker.start()
    app.state.worker = worker
    app.state.introspect_key = _introspect(heartbeats)
    try:
        yield
    finally:
        app.state.worker = None
        app.state.introspect_key = None
        # A running job is handed back to the queue at its next batch (fail with retry).
        await run_in_threadpool(worker.stop)
        memory.close()
        heartbeats.close()


def _readiness(app: FastAPI) -> Mapping[str, str]:
    worker: TrainerWorker | None = getattr(app.state, "worker", None)
    if worker is None:
        return {"policy": "loading"}
    return {"policy": "ok", "worker": "ok" if worker.alive else "stopped", "memory": worker.status.memory}


def create_app(
    settings: TrainerSettings | None = None,
    *,
    policy: AdaptablePolicy | None = None,
    memory_client: MemoryClient | None = None,
    heartbeat_client: MemoryClient | None = None,
) -> FastAPI:
    settings = settings or TrainerSettings.model_validate({})
    app_ref: list[FastAPI] = []
    app = create_service_app(
        service=SERVICE,
        version=VERSION,
        settings=settings,
        routers=[router],
        lifespan=lifespan,
        readiness=_readiness,
        description=DESCRIPTION,
        key_resolver=memory_key_resolver(lambda: getattr(app_ref[0].state, "introspect_key", None)),
    )
    app_ref.append(app)
    app.state.policy = policy
    app.state.memory_client = memory_client
    app.state.heartbeat_client = heartbeat_client
    return app
