"""Who may call what: the roles, API keys and the audit trail (the memory service stores both)."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, Field

from expres.schemas.common import StrictModel

Role = Literal["robot", "operator", "service", "admin"]
ROLES: tuple[Role, ...] = ("robot", "operator", "service", "admin")
ROLE_DUTIES: dict[Role, str] = {
    "robot": "act, report outcomes, post demonstrations, read jobs and adapters",
    "operator": "what a robot may, plus adaptations, activation, canaries, deletion, cycles, the audit trail",
    "service": "what the inference service and trainers call on the memory: experiences, retrieval, "
    "batches, job claims and heartbeats, adapter publication",
    "admin": "everything, keys included",
}
# A request the inference service makes on an operator's behalf names that caller in this header; the
# memory trusts it from a `service` key only, and the audit trail records both names.
ON_BEHALF_OF_HEADER = "X-Expres-On-Behalf-Of"
KEY_PREFIX = "expres_"
KeyName = Field(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


class KeyCreate(StrictModel):
    name: str = KeyName
    role: Role


class KeyUpdate(StrictModel):
    role: Role


class KeyInfo(BaseModel):
    """A stored key: never the key itself, only its first characters (to tell keys apart)."""

    id: int
    name: str
    role: Role
    prefix: str = Field(description="The key's first 12 characters.")
    created_at: datetime
    created_by: str | None = Field(description="The key name that created it.")
    revoked_at: datetime | None = None


class KeyCreated(KeyInfo):
    key: str = Field(description="The key in clear: shown once, stored only as a SHA-256 hash.")


class KeyList(BaseModel):
    items: list[KeyInfo]


class KeyIntrospect(StrictModel):
    key: str = Field(min_length=1, max_length=200)


class Principal(BaseModel):
    """Who a key is: what the other services ask the memory about a key a caller sent them."""

    name: str
    role: Role


class IntrospectResponse(BaseModel):
    principal: Principal | None = Field(description="null: the key is unknown or revoked.")


class AuditEntry(BaseModel):
    id: int
    at: datetime
    service: str = Field(description="The service that answered.")
    actor: str = Field(description="The key name of whoever asked (the operator behind a service).")
    role: str
    via: str | None = Field(description="The service key that relayed the request, if one did.")
    method: str
    path: str
    status: int = Field(description="The HTTP status of the answer: the outcome.")
    request_id: str | None = None


class AuditPage(BaseModel):
    items: list[AuditEntry] = Field(description="Newest first.")
    next_before: int | None = Field(description="Pass as `before` for the next (older) page; null: the end.")
