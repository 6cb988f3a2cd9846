"""API routes whose JSON bodies are parsed by pydantic-core (jiter) instead of the standard `json`.

A camera frame arrives as a ~200 kB base64 string and an experience as 1024 floats: `json.loads` +
validation of a `/v1/act` body costs several times what `pydantic_core.from_json` does (the same model validation runs afterwards, the same 422s come back).

The hot routes (`@direct`: a robot's act, a steered query's retrieval) skip FastAPI's dependency solving
altogether: their endpoint takes one JSON body model and dependencies that read the request alone, so
the route calls those and validates the body itself, with the same statuses and error bodies (no
`dependency_overrides` apply to them), and
skips a fixed cost per request that matters at a robot's query rate (measured: docs/benchmarks.md,
"The act stream").
"""

from __future__ import annotations

import inspect
import json
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from typing import Annotated, Any, get_args, get_origin, get_type_hints

import pydantic_core
from fastapi import APIRouter, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.params import Depends
from fastapi.routing import APIRoute
from pydantic import BaseModel, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException

from expres.schemas.common import ErrorResponse
from expres.services.common.auth import Authenticator, route_access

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
        self.plan = _direct_plan(path, endpoint) if getattr(endpoint, DIRECT_ATTRIBUTE, False) else None
        super().__init__(path, endpoint, **kwargs)
        # A direct route runs no dependency of the route's or the router's, nor `dependency_overrides`;
        # the app-wide authenticator's work is done by `parse_with_jiter` below.
        extra = [d for d in self.dependencies if not isinstance(d.dependency, Authenticator)]
        if self.plan is not None and extra:
            raise TypeError(f"direct route {path}: route or router dependencies {extra} would not run")

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler() if self.plan is None else self.plan.handler
        access = self.access

        async def parse_with_jiter(request: Request) -> Response:
            # Key, role and rate budget before the body is read: a refused frame costs its headers only.
            authenticator = getattr(request.app.state, "authenticator", None)
            if authenticator is not None:
                await authenticator.authenticate_early(request)
            await access.check(request)
            return await handler(_JiterRequest(request.scope, request.receive, request._send))

        return parse_with_jiter


DIRECT_ATTRIBUTE = "__expres_direct__"


def direct(endpoint: Callable[..., Any]) -> Callable[..., Any]:
    """Mark a hot route to skip FastAPI's dependency solving (see the module's docstring); put it under
    `@admits`. The route refuses to build unless its endpoint fits."""
    setattr(endpoint, DIRECT_ATTRIBUTE, True)
    return endpoint


@dataclass(frozen=True)
class _DirectPlan:
    endpoint: Callable[..., Any]
    body_name: str
    body_model: type[BaseModel]
    dependencies: tuple[tuple[str, Callable[[Request], Any]], ...]
    is_async: bool

    async def handler(self, request: Request) -> Response:
        # In FastAPI's order: the body is read and parsed (invalid JSON is answered first), then the
        # dependencies run (a 503 while loading wins over an invalid body), then the body is validated.
        try:
            content = await request.body()
        except HTTPException:
            raise
        except Exception as exc:  # the client went away mid-body, ...: FastAPI's answer to it
            raise HTTPException(400, "There was an error parsing the body") from exc
        parsed = _parsed(request, content)
        values = {name: await dependency(request) for name, dependency in self.dependencies}
        values[self.body_name] = _validated(self.body_model, content, parsed)
        if self.is_async:
            answer = await self.endpoint(**values)
        else:
            answer = await run_in_threadpool(self.endpoint, **values)
        assert isinstance(answer, Response)
        return answer


def _direct_plan(path: str, endpoint: Callable[..., Any]) -> _DirectPlan:
    hints = get_type_hints(endpoint, include_extras=True)
    if hints.get("return") is not Response:
        raise TypeError(f"direct route {path}: the endpoint must return a Response (e.g. model_response)")
    body: tuple[str, type[BaseModel]] | None = None
    dependencies: list[tuple[str, Callable[[Request], Any]]] = []
    for name in inspect.signature(endpoint).parameters:
        hint = hints[name]
        marks = (
            [m for m in get_args(hint)[1:] if isinstance(m, Depends)] if get_origin(hint) is Annotated else []
        )
        if marks and _reads_the_request_alone(marks[0].dependency):
            dependencies.append((name, marks[0].dependency))  # type: ignore[arg-type]
        elif not marks and isinstance(hint, type) and issubclass(hint, BaseModel) and body is None:
            body = (name, hint)
        else:
            raise TypeError(
                f"direct route {path}: parameter {name!r} is neither the one JSON body model nor an async "
                "dependency of the request alone"
            )
    if body is None:
        raise TypeError(f"direct route {path}: the endpoint takes no JSON body model")
    return _DirectPlan(endpoint, body[0], body[1], tuple(dependencies), inspect.iscoroutinefunction(endpoint))


def _reads_the_request_alone(dependency: Any) -> bool:
    if not inspect.iscoroutinefunction(dependency):
        return False
    parameters = list(inspect.signature(dependency).parameters.values())
    hints = get_type_hints(dependency)
    return len(parameters) == 1 and hints.get(parameters[0].name) is Request


_NOT_JSON = object()  # a body whose content type is not JSON: FastAPI validates its bytes, no object


def _parsed(request: Request, content: bytes) -> Any:
    """The body's JSON value, as FastAPI reads it: only under a JSON content type."""
    if not content:
        return None
    kind = request.headers.get("content-type", "").partition(";")[0].strip().lower()
    main, _, subtype = kind.partition("/")
    if main != "application" or not (subtype == "json" or subtype.endswith("+json")):
        return _NOT_JSON
    try:
        return pydantic_core.from_json(content)
    except ValueError as exc:
        error = {
            "type": "json_invalid",
            "loc": ("body", 0),
            "msg": "JSON decode error",
            "ctx": {"error": str(exc)},
        }
        raise RequestValidationError([error]) from exc


def _validated(model: type[BaseModel], content: bytes, parsed: Any) -> BaseModel:
    """The body validated as FastAPI validates it: empty is `missing`, bytes are no object, and every
    error's location starts with `body`."""
    if not content:
        raise RequestValidationError([{"type": "missing", "loc": ("body",), "msg": "Field required"}])
    value = content if parsed is _NOT_JSON else parsed
    try:
        return model.model_validate(value, from_attributes=True)  # as FastAPI validates a body
    except ValidationError as exc:
        errors = exc.errors(include_url=False, include_input=False)
        raise RequestValidationError([{**e, "loc": ("body", *e["loc"])} for e in errors]) from exc


def api_router(**kwargs: Any) -> APIRouter:
    """`APIRouter(**kwargs)` with the fast JSON body parser; every service router is made with it."""
    return APIRouter(route_class=JiterRoute, **kwargs)


def model_response(answer: BaseModel) -> Response:
    """The answer serialised once: returned as a model, FastAPI would validate what it was just built
    from a second time against the route's `response_model` (for a batch, every embedding again)."""
    return Response(content=answer.model_dump_json(), media_type="application/json")
