"""API routes whose JSON bodies are parsed by pydantic-core (jiter) instead of the standard `json`.

A camera frame arrives as a ~200 kB base64 string and an experience as 1024 floats: `json.loads` +
validation of a `/v1/act` body costs several times what `pydantic_core.from_json` does (the same model validation runs afterwards, the same 422s come back).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Coroutine
from typing import Any

import pydantic_core
from fastapi import APIRouter, Request, Response
from fastapi.routing import APIRoute
from pydantic import BaseModel

from expres.schemas.common import ErrorResponse
from expres.services.common.auth import route_access

LIMITED_RESPONSE: dict[int | str, dict[str, Any]] = {
    429: {
        "model": ErrorResponse,
        "description": "The key's rate budget is spent; retry after Retry-After seconds.",
    }
}
FORBIDDEN_RESPONSE: dict[int | str, dict[str, Any]] = {
    403: {
        "model": ErrorResponse,
        "description": "The key's role may not call this route (`detail` names the roles), or the key is "
        "bound to a site and the request is for another (`errors` names the field).",
    }
}


class _JiterRequest(Request):
    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            body = await self.body()
            try:
                self._json = pydantic_core.from_json(body)
            except ValueError as exc:
                # FastAPI answers a JSONDecodeError with its 422 `json_invalid`; keep that contract.
                raise json.JSONDecodeError(str(exc), body.decode("utf-8", "replace"), 0) from exc
        return self._json


class JiterRoute(APIRoute):
    """Every service route: bodies parsed by jiter, and the roles its endpoint declares with
    `@admits` (expres.services.common.auth) checked and shown in the OpenAPI document."""

    def __init__(self, path: str, endpoint: Callable[..., Any], **kwargs: Any) -> None:
        access = route_access(endpoint)
        if access is None:
            raise TypeError(f"route {path} declares no roles: put @admits(...) under its router decorator")
        kwargs["openapi_extra"] = {**(kwargs.get("openapi_extra") or {}), **access.openapi()}
        limited = LIMITED_RESPONSE if access.limit is not None else {}
        kwargs["responses"] = {**FORBIDDEN_RESPONSE, **limited, **(kwargs.get("responses") or {})}
        self.access = access
        super().__init__(path, endpoint, **kwargs)

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        access = self.access

        async def parse_with_jiter(request: Request) -> Response:
            # Key, role and rate budget before the body is read: a refused frame costs its headers only.
            authenticator = getattr(request.app.state, "authenticator", None)
            if authenticator is not None:
                await authenticator.authenticate_early(request)
            await access.check(request)
            return await handler(_JiterRequest(request.scope, request.receive, request._send))

        return parse_with_jiter


def api_router(**kwargs: Any) -> APIRouter:
    """`APIRouter(**kwargs)` with the fast JSON body parser; every service router is made with it."""
    return APIRouter(route_class=JiterRoute, **kwargs)


def model_response(answer: BaseModel) -> Response:
    """The answer serialised once: returned as a model, FastAPI would validate what it was just built
    from a second time against the route's `response_model` (for a batch, every embedding again)."""
    return Response(content=answer.model_dump_json(), media_type="application/json")
