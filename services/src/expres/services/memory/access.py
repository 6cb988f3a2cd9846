"""API keys and the audit trail, in the memory's database (so every replica sees the same ones).

A key is `expres_` + 43 url-safe characters (256 random bits), printed once at creation; the database
keeps its SHA-256, its first 12 characters (to tell keys apart in a listing), its name, role and, for a
robot, the site it is bound to. A revoked key keeps its row, so names in the audit trail still resolve;
an active name is unique.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Sequence
from datetime import datetime, timezone
from typing import Any

from sqlalchemy import Engine, desc, insert, select, update

from expres.schemas.auth import (
    KEY_PREFIX,
    SITE_BOUND_ROLES,
    AuditEntry,
    AuditPage,
    KeyCreated,
    KeyInfo,
    KeyUpdate,
    Principal,
    Role,
    check_site_binding,
)
from expres.services.common.auth import key_hash
from expres.services.common.exceptions import ConflictError, InvalidInputError, NotFoundError
from expres.services.memory.db import api_keys, audit_log

PREFIX_LENGTH = 12


def _when(value: float | None) -> datetime | None:
    return None if value is None else datetime.fromtimestamp(value, tz=timezone.utc)


def _info(row: Any) -> KeyInfo:
    return KeyInfo(
        id=row.id,
        name=row.name,
        role=row.role,
        site=row.site,
        prefix=row.prefix,
        created_at=_when(row.created_at),
        created_by=row.created_by,
        revoked_at=_when(row.revoked_at),
    )


class KeyStore:
    def __init__(self, engine: Engine) -> None:
        self.engine = engine

    def create(self, name: str, role: Role, created_by: str | None, site: str | None = None) -> KeyCreated:
        _check_binding(role, site)
        key = KEY_PREFIX + secrets.token_urlsafe(32)
        with self.engine.begin() as connection:
            taken = connection.execute(
                select(api_keys.c.id).where(api_keys.c.name == name, api_keys.c.revoked_at.is_(None))
            ).first()
            if taken is not None:
                raise ConflictError(
                    f"an active key is already named {name!r}; revoke it first or pick another name"
                )
            inserted = connection.execute(
                insert(api_keys).values(
                    name=name,
                    role=role,
                    site=site,
                    key_sha256=key_hash(key),
                    prefix=key[:PREFIX_LENGTH],
                    created_at=time.time(),
                    created_by=created_by,
                )
            )
            row_id = inserted.inserted_primary_key[0] if inserted.inserted_primary_key else None
            row = connection.execute(select(api_keys).where(api_keys.c.id == row_id)).one()
        return KeyCreated(**_info(row).model_dump(), key=key)

    def provision(self, name: str, role: Role, key: str) -> bool:
        """Hold `key` under `name` (a key handed to a service in its environment): nothing when it is
        already the active key of that name; else the old one is revoked and this one stored. True when
        something changed. Replicas starting together: the unique hash lets one insert win."""
        digest = key_hash(key)
        with self.engine.begin() as connection:
            current = connection.execute(
                select(api_keys).where(api_keys.c.name == name, api_keys.c.revoked_at.is_(None))
            ).first()
            if current is not None and current.key_sha256 == digest and current.role == role:
                return False
            holder = connection.execute(select(api_keys).where(api_keys.c.key_sha256 == digest)).first()
            if holder is not None and holder.name != name:
                raise ConflictError(f"the key given for {name!r} is already the key of {holder.name!r}")
            now = time.time()
            if current is not None:
                connection.execute(update(api_keys).where(api_keys.c.id == current.id).values(revoked_at=now))
            if holder is not None:  # this very key, revoked earlier or with another role: active again
                connection.execute(
                    update(api_keys).where(api_keys.c.id == holder.id).values(role=role, revoked_at=None)
                )
            else:
                connection.execute(
                    insert(api_keys).values(
                        name=name,
                        role=role,
                        key_sha256=digest,
                        prefix=key[:PREFIX_LENGTH],
                        created_at=now,
                        created_by="(service_keys setting)",
                    )
                )
        return True

    def list(self, include_revoked: bool = False) -> list[KeyInfo]:
        query = select(api_keys).order_by(api_keys.c.id)
        if not include_revoked:
            query = query.where(api_keys.c.revoked_at.is_(None))
        with self.engine.connect() as connection:
            return [_info(row) for row in connection.execute(query)]

    def revoke(self, name: str) -> KeyInfo:
        """Revoke the active key of this name; once revoked, the same call answers its row again."""
        with self.engine.begin() as connection:
            row = connection.execute(
                select(api_keys).where(api_keys.c.name == name, api_keys.c.revoked_at.is_(None))
            ).first()
            if row is None:
                revoked = connection.execute(
                    select(api_keys).where(api_keys.c.name == name).order_by(desc(api_keys.c.id))
                ).first()
                if revoked is None:
                    raise NotFoundError(f"no key is named {name!r}")
                return _info(revoked)
            connection.execute(update(api_keys).where(api_keys.c.id == row.id).values(revoked_at=time.time()))
            row = connection.execute(select(api_keys).where(api_keys.c.id == row.id)).one()
        return _info(row)

    def update(self, name: str, change: KeyUpdate) -> KeyInfo:
        """Another role and/or site for the active key of this name (a field the change leaves out stays):
        effective everywhere within the cache bound."""
        with self.engine.begin() as connection:
            row = connection.execute(
                select(api_keys).where(api_keys.c.name == name, api_keys.c.revoked_at.is_(None))
            ).first()
            if row is None:
                raise NotFoundError(f"no active key is named {name!r}")
            given = change.model_fields_set
            role = change.role if "role" in given and change.role is not None else row.role
            site = change.site if "site" in given else row.site
            if site is not None and "site" not in given and role not in SITE_BOUND_ROLES:
                raise InvalidInputError(
                    "site",
                    f"key {name!r} is bound to site {site!r}, which a {role} key cannot be; "
                    "send `site: null` with the new role",
                )
            _check_binding(role, site)
            connection.execute(update(api_keys).where(api_keys.c.id == row.id).values(role=role, site=site))
            row = connection.execute(select(api_keys).where(api_keys.c.id == row.id)).one()
        return _info(row)

    def principal(self, key: str) -> Principal | None:
        """Who an active key is; None for an unknown or revoked one."""
        with self.engine.connect() as connection:
            row = connection.execute(
                select(api_keys.c.name, api_keys.c.role, api_keys.c.site).where(
                    api_keys.c.key_sha256 == key_hash(key), api_keys.c.revoked_at.is_(None)
                )
            ).first()
        return None if row is None else Principal(name=row.name, role=row.role, site=row.site)


def _check_binding(role: Role, site: str | None) -> None:
    try:
        check_site_binding(role, site)
    except ValueError as exc:
        raise InvalidInputError("site", str(exc)) from None


class AuditLog:
    def __init__(self, engine: Engine, service: str) -> None:
        self.engine = engine
        self.service = service

    def record(
        self,
        actor: str,
        role: str,
        via: str | None,
        method: str,
        path: str,
        status: int,
        request_id: str | None,
    ) -> None:
        with self.engine.begin() as connection:
            connection.execute(
                insert(audit_log).values(
                    at=time.time(),
                    service=self.service,
                    actor=actor[:100],
                    role=role,
                    via=via,
                    method=method,
                    path=path[:1000],
                    status=status,
                    request_id=request_id,
                )
            )

    def page(
        self,
        limit: int = 100,
        before: int | None = None,
        actor: str | None = None,
        path_prefix: str | None = None,
        since: datetime | None = None,
    ) -> AuditPage:
        query = select(audit_log).order_by(desc(audit_log.c.id)).limit(limit + 1)
        if before is not None:
            query = query.where(audit_log.c.id < before)
        if actor is not None:
            query = query.where(audit_log.c.actor == actor)
        if path_prefix is not None:
            query = query.where(audit_log.c.path.startswith(path_prefix, autoescape=True))
        if since is not None:
            query = query.where(audit_log.c.at >= since.timestamp())
        with self.engine.connect() as connection:
            rows: Sequence[Any] = connection.execute(query).all()
        items = [AuditEntry(**{**row._mapping, "at": _when(row.at)}) for row in rows[:limit]]
        return AuditPage(items=items, next_before=items[-1].id if len(rows) > limit else None)
