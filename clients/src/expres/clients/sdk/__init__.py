"""Typed HTTP clients of the ExpReS services (httpx + pydantic + numpy only: no torch, no FastAPI).

    from expres.clients.sdk import ExpresClient
    with ExpresClient("http://127.0.0.1:8000", api_key=key) as robot:
        chunk = robot.act("put the mug on the plate", frame, episode_id="ep-1", step_index=0).actions

Sync and async clients share their request builders, error mapping and retry policy; errors are one
hierarchy under `ExpresError` whose messages carry the server's `detail`, the status and request id.
"""

from expres.clients.sdk.errors import (
    APIError,
    BadRequest,
    Conflict,
    ExpresError,
    Forbidden,
    NotFound,
    PayloadTooLarge,
    RateLimited,
    RequestTimeout,
    ServerError,
    ServiceUnavailable,
    TransportError,
    Unauthorized,
    ValidationFailed,
    WaitTimeout,
)
from expres.clients.sdk.inference import AsyncExpresClient, ExpresClient
from expres.clients.sdk.memory import AsyncMemoryClient, MemoryClient
from expres.clients.sdk.retry import RetryPolicy

__all__ = [
    "APIError",
    "AsyncExpresClient",
    "AsyncMemoryClient",
    "BadRequest",
    "Conflict",
    "ExpresClient",
    "ExpresError",
    "Forbidden",
    "MemoryClient",
    "NotFound",
    "PayloadTooLarge",
    "RateLimited",
    "RequestTimeout",
    "RetryPolicy",
    "ServerError",
    "ServiceUnavailable",
    "TransportError",
    "Unauthorized",
    "ValidationFailed",
    "WaitTimeout",
]
