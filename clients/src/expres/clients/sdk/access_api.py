"""Call builders of the memory service's key and audit endpoints (`/v1/keys`, `/v1/audit`)."""

from __future__ import annotations

from datetime import datetime

from expres.clients.sdk.transport import Call, json_body, parse_as, path_segment, query
from expres.schemas.auth import (
    AuditPage,
    IntrospectResponse,
    KeyCreate,
    KeyCreated,
    KeyInfo,
    KeyIntrospect,
    KeyList,
    KeyUpdate,
    Role,
)


def create_key(name: str, role: Role, site: str | None = None) -> Call[KeyCreated]:
    body = json_body(KeyCreate(name=name, role=role, site=site))
    return Call("POST", "/v1/keys", parse_as(KeyCreated), content=body)


def list_keys(include_revoked: bool = False) -> Call[KeyList]:
    return Call("GET", "/v1/keys", parse_as(KeyList), params=query(include_revoked=include_revoked))


def revoke_key(name: str) -> Call[KeyInfo]:
    # Revoking a revoked key answers its row again, changing nothing: safe to retry.
    return Call("POST", f"/v1/keys/{path_segment(name)}/revoke", parse_as(KeyInfo), idempotent=True)


def update_key(name: str, change: KeyUpdate) -> Call[KeyInfo]:
    """Only the fields the change was given are sent: the others stay as stored (`site` None unbinds)."""
    body = change.model_dump_json(exclude_unset=True).encode()
    return Call("PATCH", f"/v1/keys/{path_segment(name)}", parse_as(KeyInfo), content=body, idempotent=True)


def introspect_key(key: str) -> Call[IntrospectResponse]:
    return Call(
        "POST",
        "/v1/keys/introspect",
        parse_as(IntrospectResponse),
        content=json_body(KeyIntrospect(key=key)),
        idempotent=True,
    )


def audit(
    limit: int = 100,
    before: int | None = None,
    actor: str | None = None,
    path_prefix: str | None = None,
    since: datetime | None = None,
) -> Call[AuditPage]:
    params = query(
        limit=limit,
        before=before,
        actor=actor,
        path_prefix=path_prefix,
        since=None if since is None else since.isoformat(),
    )
    return Call("GET", "/v1/audit", parse_as(AuditPage), params=params)
