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


def _validation_errors(errors: Sequence[Any]) -> list[FieldError]:
    return [
        FieldError(
            # An unreadable body has no field to name but itself (FastAPI locates it at a character).
            field="body" if error.get("type") == "json_invalid" else field_path(error.get("loc", ())),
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


Answer = tuple[int, str, list[FieldError] | None, dict[str, str] | None]


def answer_of(exc: Exception) -> Answer | None:
    """(status, detail, field errors, headers) of an expected error; None for any other exception (a
    bug, answered 500). The HTTP handlers below and the act stream answer with it alike."""
    if isinstance(exc, RequestValidationError):
        errors = _validation_errors(exc.errors())
        detail = "; ".join(f"{error.field}: {error.message}" for error in errors) or "invalid request"
        return 422, detail, errors, None
    if isinstance(exc, ServiceError):
        field_errors = None
        headers = None
        if isinstance(exc, InvalidInputError | ForbiddenError):
            field_errors = [FieldError(field=exc.field, message=exc.message, type="value_error")]
        if isinstance(exc, UnavailableError):
            headers = {"Retry-After": str(exc.retry_after_s)}
        return exc.status_code, exc.detail, field_errors, headers
    if isinstance(exc, StarletteHTTPException):
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        return exc.status_code, detail, None, dict(exc.headers or {}) or None
    return None


async def _on_expected_error(_: Request, exc: Exception) -> JSONResponse:
    answer = answer_of(exc)
    assert answer is not None  # installed for the exception types `answer_of` knows
    return error_response(*answer)


def install_error_handlers(app: FastAPI) -> None:
    for kind in (RequestValidationError, ServiceError, StarletteHTTPException):
        app.add_exception_handler(kind, _on_expected_error)
    # Unexpected exceptions are answered by `RequestContextMiddleware`, which still knows the request id.


def declared(codes: dict[int, str]) -> dict[int | str, dict[str, Any]]:
    """`responses=` for a route: each error status it can answer, with the shared error body, so that the
    OpenAPI document says what the route does (401, 413, 422 and 503 are declared for every route by the
    app)."""
    return {code: {"model": ErrorResponse, "description": description} for code, description in codes.items()}


# What every write that reaches the disk can answer (expres.services.common.exceptions.StorageFullError).
STORAGE_FULL: dict[int, str] = {507: "The storage (data directory or database) is full: nothing was stored."}
