"""The inference service's link to the memory service: SDK errors -> this service's HTTP errors, and
the memory's reachability, which `/readyz` reports and writes depend on.

While the memory service is down, `/v1/act` keeps serving (it needs nothing stored), and every write
is answered 503 with Retry-After: the caller keeps its data and retries; nothing is silently dropped.
"""

from __future__ import annotations

from collections.abc import Awaitable
from typing import TypeVar

from expres.clients.sdk import (
    APIError,
    AsyncMemoryClient,
    Conflict,
    NotFound,
    ServiceUnavailable,
    TransportError,
    ValidationFailed,
)
from expres.services.common.exceptions import (
    ConflictError,
    InvalidInputError,
    NotFoundError,
    ServiceError,
    UnavailableError,
)

T = TypeVar("T")


class UpstreamError(ServiceError):
    """The memory service answered a valid request with an error of its own: 502."""

    status_code = 502


class MemoryLink:
    def __init__(self, client: AsyncMemoryClient, retry_after_s: int) -> None:
        self.client = client
        self.retry_after_s = retry_after_s
        self.state = "unknown: not contacted yet"

    def _mark(self, state: str) -> None:
        if state != self.state:
            self.state = state

    async def call(self, what: str, pending: Awaitable[T]) -> T:
        """Await one SDK call; its failure becomes the HTTP error this service answers with."""
        try:
            result = await pending
        except (TransportError, ServiceUnavailable) as exc:
            self._mark(f"unreachable: {_first_line(exc)}")
            raise UnavailableError(
                f"memory service unavailable, could not {what}; nothing was stored, retry later "
                f"({_first_line(exc)})",
                retry_after_s=self.retry_after_s,
            ) from exc
        except NotFound as exc:
            self._mark("ok")
            raise NotFoundError(exc.detail) from exc
        except Conflict as exc:
            self._mark("ok")
            raise ConflictError(exc.detail) from exc
        except ValidationFailed as exc:
            self._mark("ok")
            field = exc.errors[0].field if exc.errors else "body"
            raise InvalidInputError(field, f"memory service refused it to {what}: {exc.detail}") from exc
        except APIError as exc:
            self._mark("ok")
            raise UpstreamError(f"memory service failed to {what}: {exc.status_code} {exc.detail}") from exc
        self._mark("ok")
        return result

    async def probe(self) -> bool:
        try:
            await self.call("answer a health check", self.client.healthz())
        except ServiceError:
            return False
        return True


def _first_line(exc: BaseException) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__
