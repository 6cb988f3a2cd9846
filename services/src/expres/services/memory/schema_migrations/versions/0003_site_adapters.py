"""Adapters per site: the one active adapter becomes the active adapter of its site.

Adapters carry their site in their metadata (JSON; adapters from before sites belong to the default
site). The registry's single `active_adapter` value becomes the `site_adapters` map, with the adapter
that was active entered under its site.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-19
"""

from __future__ import annotations

import json

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

_OLD_KEY = "active_adapter"
_NEW_KEY = "site_adapters"
_DEFAULT_SITE = "deployment"  # frozen: the default site when this revision was written

_meta = sa.table("store_meta", sa.column("key", sa.String), sa.column("value", sa.Text))
_adapters = sa.table("adapters", sa.column("id", sa.String), sa.column("metadata", sa.Text))


def _value(connection: sa.Connection, key: str) -> str | None:
    return connection.execute(sa.select(_meta.c.value).where(_meta.c.key == key)).scalar()


def upgrade() -> None:
    connection = op.get_bind()
    old = _value(connection, _OLD_KEY)
    sites: dict[str, dict[str, object]] = {}
    if old is not None:
        active = json.loads(old)
        metadata = connection.execute(
            sa.select(_adapters.c.metadata).where(_adapters.c.id == active["id"])
        ).scalar()
        site = (json.loads(metadata).get("site") or _DEFAULT_SITE) if metadata else None
        if site is not None:
            sites[site] = {"id": active["id"], "activated_at": active["activated_at"]}
        connection.execute(sa.delete(_meta).where(_meta.c.key == _OLD_KEY))
    if sites and _value(connection, _NEW_KEY) is None:
        connection.execute(sa.insert(_meta).values(key=_NEW_KEY, value=json.dumps(sites, sort_keys=True)))


def downgrade() -> None:
    """Keeps the default site's active adapter (the one an older version would serve); canaries and
    the other sites' choices are dropped."""
    connection = op.get_bind()
    new = _value(connection, _NEW_KEY)
    if new is None:
        return
    entry = json.loads(new).get(_DEFAULT_SITE) or {}
    connection.execute(sa.delete(_meta).where(_meta.c.key == _NEW_KEY))
    if entry.get("id") is not None:
        value = json.dumps({"id": entry["id"], "activated_at": entry["activated_at"]})
        connection.execute(sa.insert(_meta).values(key=_OLD_KEY, value=value))
