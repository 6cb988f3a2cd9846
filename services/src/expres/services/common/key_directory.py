"""Who an issued key is, for a service that does not hold the keys: it asks the memory service
(`POST /v1/keys/introspect`, with its own `service` key); `Authenticator` caches the answers."""

from __future__ import annotations

from collections.abc import Awaitable, Callable

from expres.schemas.auth import Principal
from expres.services.common.auth import KeyResolver
from expres.services.common.exceptions import UnavailableError

# The memory's answer about a key, through the service's memory client (None: no client yet).
Introspect = Callable[[str], Awaitable[Principal | None]]


def memory_key_resolver(introspect_of: Callable[[], Introspect | None]) -> KeyResolver:
    async def resolve(key: str) -> Principal | None:
        introspect = introspect_of()
        if introspect is None:
            raise UnavailableError("the service is still starting (no memory client to check keys with)")
        try:
            return await introspect(key)
        except Exception as exc:  # whatever the memory client raised: the key could not be checked
            raise UnavailableError(
                f"cannot check the key: the memory service did not answer ({exc})"
            ) from exc

    return resolve
