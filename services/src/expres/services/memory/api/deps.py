"""Route dependencies: the cores the lifespan put on `app.state`.

`async def` although they never await: FastAPI runs a plain `def` dependency on its thread pool, a
thread hop per request for an attribute lookup.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from expres.services.common.exceptions import UnavailableError
from expres.services.memory.access import AuditLog, KeyStore
from expres.services.memory.adapter_registry import AdapterRegistry
from expres.services.memory.jobs import JobQueue
from expres.services.memory.store import ExperienceStore


def _state(request: Request, name: str) -> object:
    value = getattr(request.app.state, name, None)
    if value is None:
        raise UnavailableError(f"the memory service is still starting ({name} not loaded)")
    return value


async def get_store(request: Request) -> ExperienceStore:
    return _state(request, "store")  # type: ignore[return-value]


async def get_jobs(request: Request) -> JobQueue:
    return _state(request, "jobs")  # type: ignore[return-value]


async def get_adapters(request: Request) -> AdapterRegistry:
    return _state(request, "adapters")  # type: ignore[return-value]


Store = Annotated[ExperienceStore, Depends(get_store)]
Jobs = Annotated[JobQueue, Depends(get_jobs)]
Adapters = Annotated[AdapterRegistry, Depends(get_adapters)]


async def get_keys(request: Request) -> KeyStore:
    return _state(request, "keys")  # type: ignore[return-value]


async def get_audit(request: Request) -> AuditLog:
    return _state(request, "audit")  # type: ignore[return-value]


Keys = Annotated[KeyStore, Depends(get_keys)]
Audit = Annotated[AuditLog, Depends(get_audit)]
