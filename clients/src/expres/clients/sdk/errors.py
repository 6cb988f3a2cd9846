"""The SDK's one exception hierarchy, and the pure mapping from an error response to an exception.

    ExpresError
    ├── TransportError          the request got no HTTP answer (refused, reset, DNS, ...)
    │   └── RequestTimeout      ... because a connect/read/write/pool timeout ran out
    ├── WaitTimeout             a wait for a state (an adaptation to finish) passed its deadline
    └── APIError                the service answered with a 4xx/5xx status
        ├── BadRequest (400), Unauthorized (401), Forbidden (403), NotFound (404), Conflict (409),
        │   PayloadTooLarge (413), ValidationFailed (422), RateLimited (429)
        └── ServerError (5xx)
            └── ServiceUnavailable (502, 503, 504)

Every `APIError` carries what the service said (`detail`, the per-field `errors` of
`expres.schemas.common.ErrorResponse`), the status, the request id and the request line, and puts them all in
its message so that a log line of the exception is enough to find the server-side log line.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import httpx
from pydantic import ValidationError

from expres.schemas.common import ErrorResponse, FieldError

REQUEST_ID_HEADER = "X-Request-ID"


class ExpresError(Exception):
    """Base of every error the SDK raises."""


class TransportError(ExpresError):
    """No HTTP answer: the connection was refused or broken, or the name did not resolve."""

    def __init__(self, message: str, *, method: str, url: str, request_id: str | None = None) -> None:
        super().__init__(message)
        self.method = method
        self.url = url
        self.request_id = request_id


class RequestTimeout(TransportError, TimeoutError):
    """A connect, read, write or pool timeout ran out before the answer arrived."""


class WaitTimeout(ExpresError, TimeoutError):
    """A wait for a state (an adaptation to finish) ran past its deadline; the last state is kept."""

    def __init__(self, message: str, last: object = None) -> None:
        super().__init__(message)
        self.last = last


class APIError(ExpresError):
    """The service answered with an error status. `detail` and `errors` are the server's own words."""

    def __init__(
        self,
        *,
        status_code: int,
        detail: str,
        errors: Sequence[FieldError] = (),
        request_id: str | None = None,
        method: str = "",
        url: str = "",
        retry_after_s: float | None = None,
    ) -> None:
        self.status_code = status_code
        self.detail = detail
        self.errors = list(errors)
        self.request_id = request_id
        self.method = method
        self.url = url
        self.retry_after_s = retry_after_s
        super().__init__(self._message())

    @property
    def fields(self) -> list[str]:
        """The offending fields named by the server (`items.0.embedding`, ...)."""
        return [error.field for error in self.errors]

    def _message(self) -> str:
        lines = [f"{self.status_code} on {self.method} {self.url}: {self.detail}"]
        # A 422's detail already names each field; the list adds them when the detail is a summary.
        lines += [f"  {e.field}: {e.message}" for e in self.errors if e.field not in self.detail]
        if self.retry_after_s is not None:
            lines.append(f"  retry after {self.retry_after_s:g} s")
        if self.request_id:
            lines.append(f"  request id {self.request_id}")
        return "\n".join(lines)


class BadRequest(APIError):
    """400: the request is malformed in a way that is not a field error."""


class Unauthorized(APIError):
    """401: missing or wrong bearer token (the deployment's EXPRES_API_KEY)."""


class Forbidden(APIError):
    """403: the token is valid but not allowed to do this."""


class NotFound(APIError):
    """404: unknown id (experience, episode, job, adapter) or route."""


class Conflict(APIError):
    """409: the request contradicts stored state (duplicate outcome, finished job, other encoder)."""


class PayloadTooLarge(APIError):
    """413: the request body is over the service's size limit."""


class ValidationFailed(APIError):
    """422: invalid input; `fields` lists each offending field and `errors` says what was expected."""


class RateLimited(APIError):
    """429: too many requests; `retry_after_s` says when to come back."""


class ServerError(APIError):
    """5xx: the service failed on a valid request."""


class ServiceUnavailable(ServerError):
    """502/503/504: the service or one of its dependencies is down or not ready; see `retry_after_s`."""


_BY_STATUS: dict[int, type[APIError]] = {
    400: BadRequest,
    401: Unauthorized,
    403: Forbidden,
    404: NotFound,
    409: Conflict,
    413: PayloadTooLarge,
    422: ValidationFailed,
    429: RateLimited,
    502: ServiceUnavailable,
    503: ServiceUnavailable,
    504: ServiceUnavailable,
}


def error_class(status_code: int) -> type[APIError]:
    if status_code in _BY_STATUS:
        return _BY_STATUS[status_code]
    return ServerError if status_code >= 500 else APIError


def _error_body(response: httpx.Response) -> ErrorResponse:
    """The service's ErrorResponse; a body in another shape (a proxy's HTML page, FastAPI's default
    list of errors) still gives a readable detail."""
    try:
        return ErrorResponse.model_validate_json(response.content)
    except ValidationError:
        pass
    try:
        raw = response.json()
    except (json.JSONDecodeError, UnicodeDecodeError):
        text = response.text.strip()
        return ErrorResponse(
            detail=text[:500] or response.reason_phrase or "no error body", errors=None, request_id=None
        )
    detail = raw.get("detail") if isinstance(raw, dict) else raw
    text = detail if isinstance(detail, str) else json.dumps(detail)[:2000]
    return ErrorResponse(detail=text, errors=None, request_id=None)


def api_error(response: httpx.Response, retry_after_s: float | None = None) -> APIError:
    """The exception for an error response (status >= 400)."""
    body = _error_body(response)
    cls = error_class(response.status_code)
    return cls(
        status_code=response.status_code,
        detail=body.detail,
        errors=body.errors or (),
        request_id=body.request_id or response.headers.get(REQUEST_ID_HEADER),
        method=response.request.method,
        url=str(response.request.url),
        retry_after_s=retry_after_s,
    )
