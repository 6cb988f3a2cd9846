"""Bearer-token auth: when the service has an API key, every route but the health checks needs it."""

from __future__ import annotations

import hmac
from collections.abc import Awaitable, Callable, Collection
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.exceptions import HTTPException

# Health checks stay open so that orchestrators (docker, `expres up`) can probe without the secret.
PUBLIC_PATHS = frozenset({"/healthz", "/readyz"})

_bearer = HTTPBearer(auto_error=False, description="The deployment's EXPRES_API_KEY.")
BearerCredentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


def bearer_auth(
    api_key: str | None, public_paths: Collection[str] = PUBLIC_PATHS
) -> Callable[[Request, HTTPAuthorizationCredentials | None], Awaitable[None]]:
    """A FastAPI dependency that checks `Authorization: Bearer <api_key>`; a no-op when `api_key` is None."""

    async def require_api_key(request: Request, credentials: BearerCredentials) -> None:
        if api_key is None or request.url.path in public_paths:
            return
        if credentials is None:
            raise HTTPException(
                401,
                "missing bearer token: send `Authorization: Bearer <EXPRES_API_KEY>`",
                headers={"WWW-Authenticate": "Bearer"},
            )
        # Constant-time comparison: the time to refuse a key says nothing about how close it was.
        if not hmac.compare_digest(credentials.credentials.encode(), api_key.encode()):
            raise HTTPException(401, "invalid bearer token", headers={"WWW-Authenticate": "Bearer"})

    return require_api_key
