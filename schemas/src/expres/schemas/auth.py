"""Who may call what: the roles, API keys and the audit trail (the memory service stores both)."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, Field, ValidationInfo, field_validator, model_validator

from expres.schemas.common import StrictModel

Role = Literal["robot", "operator", "service", "admin"]
ROLES: tuple[Role, ...] = ("robot", "operator", "service", "admin")
ROLE_DUTIES: dict[Role, str] = {
    "robot": "act, report outcomes, post demonstrations, read jobs and adapters (of its site only, when "
    "the key is bound to one)",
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
# Only a robot is bound to a site: an operator, a service or an admin acts for the whole fleet.
SITE_BOUND_ROLES: tuple[Role, ...] = ("robot",)
_SITE_DESCRIPTION = (
    "The one site this robot key acts for (its `domain` label): it acts, reports and demonstrates only "
    "there, and reads only that site's jobs and adapters. null: every site."
)


def check_site_binding(role: Role | None, site: str | None) -> None:
    """A site is a robot key's binding; refusing it for other roles keeps a bound operator (which would
    half-work: adaptations and activations name sites the binding cannot check) from existing."""
    if site is not None and role is not None and role not in SITE_BOUND_ROLES:
        raise ValueError(f"only a robot key is bound to a site ({role} keys act for every site)")


class KeyCreate(StrictModel):
    name: str = KeyName
    role: Role
    site: str | None = Field(None, min_length=1, max_length=200, description=_SITE_DESCRIPTION)

    @field_validator("site")
    @classmethod
    def _site_for_robots(cls, site: str | None, info: ValidationInfo) -> str | None:
        check_site_binding(info.data.get("role"), site)
        return site


class KeyUpdate(StrictModel):
    """What to change of an active key; a field left out stays as it is (`site: null` unbinds)."""

    role: Role | None = None
    site: str | None = Field(None, min_length=1, max_length=200, description=_SITE_DESCRIPTION)

    @field_validator("role")
    @classmethod
    def _a_role(cls, role: Role | None) -> Role | None:
        if role is None:
            raise ValueError("a key always has a role: leave `role` out to keep it")
        return role

    @field_validator("site")
    @classmethod
    def _site_for_robots(cls, site: str | None, info: ValidationInfo) -> str | None:
        check_site_binding(info.data.get("role"), site)
        return site

    @model_validator(mode="after")
    def _something(self) -> KeyUpdate:
        if not self.model_fields_set:
            raise ValueError("expected `role`, `site` or both")
        return self


class KeyInfo(BaseModel):
    """A stored key: never the key itself, only its first characters (to tell keys apart)."""

    id: int
    name: str
    role: Role
    site: str | None = Field(None, description="The site a robot key is bound to; null: every site.")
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
    site: str | None = Field(None, description="The site the key is bound to; null: every site.")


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
