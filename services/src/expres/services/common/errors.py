"""One error format for every service: `{"detail": str, "errors": [...] | null, "request_id": str}`.

FastAPI's own 422 body is a list of `loc`/`msg` objects that clients have to interpret; here `detail`
is always a sentence a person can read (naming each field), and `errors` keeps the structured form.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from expres.schemas.common import ErrorResponse, FieldError
from expres.services.common.exceptions import (
    ForbiddenError,
    InvalidInputError,
    ServiceError,
    UnavailableError,
)
from expres.services.common.logs import current_request_id


def field_path(location: Sequence[Any]) -> str:
    """`("body", "items", 3, "embedding")` -> `items.3.embedding`; a query parameter keeps `query.`."""
    parts = [str(part) for part in location]
    if len(parts) > 1 and parts[0] == "body":
        parts = parts[1:]
    return ".".join(parts) if parts else "body"


def _validation_errors(errors: Sequence[dict[str, Any]]) -> list[FieldError]:
    return [
        FieldError(
            field=field_path(error.get("loc", ())),
            message=str(error.get("msg", "invalid value")).removeprefix("Value error, "),
            type=str(error.get("type", "value_error")),
        )
        for error in errors
    ]


def error_response(
    status_code: int,
    detail: str,
    errors: list[FieldError] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    body = ErrorResponse(detail=detail, errors=errors, request_id=current_request_id())
    return JSONResponse(body.model_dump(exclude_none=True), status_code=status_code, headers=headers)


async def _on_request_validation(_: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = _validation_errors(exc.errors())
    detail = "; ".join(f"{error.field}: {error.message}" for error in errors) or "invalid request"
    return error_response(422, detail, errors)


async def _on_service_error(_: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ServiceError)
    errors = None
    headers = None
    if isinstance(exc, InvalidInputError | ForbiddenError):
        errors = [FieldError(field=exc.field, message=exc.message, type="value_error")]
    if isinstance(exc, UnavailableError):
        headers = {"Retry-After": str(exc.retry_after_s)}
    return error_response(exc.status_code, exc.detail, errors, headers)


async def _on_http_exception(_: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    return error_response(exc.status_code, detail, headers=dict(exc.headers or {}) or None)


def install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(RequestValidationError, _on_request_validation)
    app.add_exception_handler(ServiceError, _on_service_error)
    app.add_exception_handler(StarletteHTTPException, _on_http_exception)
    # Unexpected exceptions are answered by `RequestContextMiddleware`, which still knows the request id.


def declared(codes: dict[int, str]) -> dict[int | str, dict[str, Any]]:
    """`responses=` for a route: each error status it can answer, with the shared error body, so that the
    OpenAPI document says what the route does (401, 413, 422 and 503 are declared for every route by the
    app)."""
    return {code: {"model": ErrorResponse, "description": description} for code, description in codes.items()}


# What every write that reaches the disk can answer (expres.services.common.exceptions.StorageFullError).
STORAGE_FULL: dict[int, str] = {507: "The storage (data directory or database) is full: nothing was stored."}
