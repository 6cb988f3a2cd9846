"""API keys (admin) and the audit trail (operator), both kept in the memory's database."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import Query, Request

from expres.schemas.auth import (
    AuditPage,
    IntrospectResponse,
    KeyCreate,
    KeyCreated,
    KeyInfo,
    KeyIntrospect,
    KeyList,
    KeyUpdate,
)
from expres.services.common.auth import admits, caller_of
from expres.services.common.errors import declared
from expres.services.common.routing import api_router
from expres.services.memory.api.deps import Audit, Keys

router = api_router(prefix="/v1", tags=["access"])


@router.post(
    "/keys",
    response_model=KeyCreated,
    status_code=201,
    summary="Create an API key with a role (a robot's optionally bound to one site); the key is in this "
    "answer only (stored as its SHA-256).",
    responses=declared({409: "An active key already has this name."}),
)
@admits(audit=True)
def create_key(body: KeyCreate, keys: Keys, request: Request) -> KeyCreated:
    return keys.create(body.name, body.role, created_by=caller_of(request).name, site=body.site)


@router.get("/keys", response_model=KeyList, summary="The keys (never the keys themselves), oldest first.")
@admits()
def list_keys(keys: Keys, include_revoked: bool = False) -> KeyList:
    return KeyList(items=keys.list(include_revoked))


@router.post(
    "/keys/{name}/revoke",
    response_model=KeyInfo,
    summary="Revoke the active key of this name: every service refuses it within EXPRES_AUTH_CACHE_S "
    "(a key already revoked: its row, unchanged).",
    responses=declared({404: "No key has this name."}),
)
@admits(audit=True)
def revoke_key(name: str, keys: Keys) -> KeyInfo:
    return keys.revoke(name)


@router.patch(
    "/keys/{name}",
    response_model=KeyInfo,
    summary="Give the active key of this name another role or site (every service within "
    "EXPRES_AUTH_CACHE_S); a field left out stays, `site: null` unbinds.",
    responses=declared({404: "No active key has this name."}),
)
@admits(audit=True)
def update_key(name: str, body: KeyUpdate, keys: Keys) -> KeyInfo:
    return keys.update(name, body)


@router.post(
    "/keys/introspect",
    response_model=IntrospectResponse,
    summary="Who a key is (null: unknown or revoked): what the other services ask about their callers.",
)
@admits("service")
def introspect_key(body: KeyIntrospect, keys: Keys) -> IntrospectResponse:
    return IntrospectResponse(principal=keys.principal(body.key))


@router.get(
    "/audit", response_model=AuditPage, summary="The audit trail of state-changing calls, newest first."
)
@admits("operator")
def audit_trail(
    audit: Audit,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    before: Annotated[int | None, Query(ge=1, description="Entries older than this id (paging).")] = None,
    actor: Annotated[str | None, Query(max_length=100, description="Only this key name's calls.")] = None,
    path_prefix: Annotated[str | None, Query(max_length=1000, description="Only paths starting so.")] = None,
    since: Annotated[datetime | None, Query(description="Only entries at or after this time.")] = None,
) -> AuditPage:
    return audit.page(limit, before, actor, path_prefix, since)
