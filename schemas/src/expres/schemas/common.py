"""Models every service shares: the error body, health and readiness answers, pagination."""

from __future__ import annotations

from typing import Annotated, Generic, TypeVar

from pydantic import BaseModel, ConfigDict, Field

ItemT = TypeVar("ItemT")

# Bounds of integers that reach storage: SQLite's INTEGER is 64-bit signed, and cycle counters are
# held as int32 in the in-memory indexes. A larger value is a 422 naming the field, never an overflow.
SQLITE_INT_MAX = 2**63 - 1
CYCLE_MAX = 2**31 - 1
StoredId = Annotated[int, Field(ge=0, le=SQLITE_INT_MAX)]


class StrictModel(BaseModel):
    """Base of request models: unknown fields are refused so that a typo in a field name is a 422,
    not a silently ignored value."""

    model_config = ConfigDict(extra="forbid")


class FieldError(BaseModel):
    field: str = Field(description="Dotted path of the offending value, e.g. `items.3.embedding`.")
    message: str = Field(description="What was wrong and what was expected.")
    type: str = Field(description="Machine-readable kind of error, e.g. `missing`, `value_error`.")


class ErrorResponse(BaseModel):
    """The body of every error answer (4xx and 5xx)."""

    detail: str = Field(description="Human-readable message; for 422 it names each offending field.")
    errors: list[FieldError] | None = Field(default=None, description="For 422: one entry per invalid field.")
    request_id: str | None = Field(
        default=None, description="The request id, also in the X-Request-ID header."
    )


class HealthResponse(BaseModel):
    status: str = Field(default="ok", description="Always `ok` when the process answers.")
    service: str
    version: str


class ReadinessResponse(BaseModel):
    ready: bool = Field(
        description="True when every check is `ok` or `degraded: ...` (the service serves, with less); "
        "the status is 503 otherwise."
    )
    service: str
    degraded: list[str] = Field(
        default_factory=list, description="Checks that are degraded: the service serves without them."
    )
    checks: dict[str, str] = Field(
        default_factory=dict,
        description="Each dependency or component and its state: `ok`, `degraded: why`, or why not ready.",
    )


class Page(BaseModel, Generic[ItemT]):
    """One page of a listing. Pass `next_cursor` back as `cursor` to get the next page."""

    items: list[ItemT]
    next_cursor: str | None = Field(
        default=None, description="Opaque cursor of the next page; null on the last."
    )
    total: int = Field(ge=0, description="Number of items matching the filters, over all pages.")
