"""Errors a service core raises without knowing about HTTP; `errors.py` maps them to status codes.

Keeping them free of FastAPI lets the plain-Python cores (stores, queues, registries) be used and tested
on their own while the HTTP layer still answers with the right status and a message naming the field.
"""

from __future__ import annotations


class ServiceError(Exception):
    """Base of the errors below; `status_code` is what the HTTP layer answers."""

    status_code = 500

    def __init__(self, detail: str) -> None:
        super().__init__(detail)
        self.detail = detail


class InvalidInputError(ServiceError):
    """Input that parsed but is unusable (wrong dimension, NaN, ...): 422 naming the field."""

    status_code = 422

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class ForbiddenError(ServiceError):
    """A caller whose key may call the route but not for this value (a robot bound to another site):
    403 naming the field."""

    status_code = 403

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class NotFoundError(ServiceError):
    """An id that does not exist: 404."""

    status_code = 404


class ConflictError(ServiceError):
    """A request that contradicts the stored state (another encoder, a job already finished): 409."""

    status_code = 409


class UnavailableError(ServiceError):
    """A dependency is down or the service is not ready yet: 503 with Retry-After."""

    status_code = 503

    def __init__(self, detail: str, retry_after_s: int = 5) -> None:
        super().__init__(detail)
        self.retry_after_s = retry_after_s


class StorageFullError(ServiceError):
    """The data directory has no space left: 507. Nothing of the request was stored; what was stored
    before is intact, and writes succeed again once space returns."""

    status_code = 507
