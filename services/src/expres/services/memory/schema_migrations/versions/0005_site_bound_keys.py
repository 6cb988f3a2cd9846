"""Keys bound to a site, and jobs that know their site as a column.

A robot key may carry the one site it acts for (`api_keys.site`); jobs get their `spec.site` as a column
(`jobs.site`, filled from the stored spec) so that a site's jobs are paged by the database, for the
robots bound to it and for `GET /v1/jobs?site=`.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-22
"""

from __future__ import annotations

import json
import time

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None

_DEFAULT_SITE = "deployment"  # frozen: the site the trainer took a job without one for, at this revision
_jobs = sa.table("jobs", sa.column("id", sa.String), sa.column("spec", sa.Text), sa.column("site", sa.String))
_keys = sa.table(
    "api_keys", sa.column("site", sa.String), sa.column("revoked_at", sa.Float), sa.column("name", sa.String)
)


def upgrade() -> None:
    with op.batch_alter_table("api_keys") as batch:
        batch.add_column(sa.Column("site", sa.String(200), nullable=True))
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("site", sa.String(200), nullable=True))
    connection = op.get_bind()
    for job_id, spec in connection.execute(sa.select(_jobs.c.id, _jobs.c.spec)).all():
        site = json.loads(spec).get("site") or _DEFAULT_SITE
        connection.execute(sa.update(_jobs).where(_jobs.c.id == job_id).values(site=site))
    op.create_index("ix_jobs_site_created", "jobs", ["site", "created_at"])


def downgrade() -> None:
    # Without the column a bound robot key would act for every site: such keys are revoked instead
    # (their rows stay, so the audit trail still names them).
    connection = op.get_bind()
    connection.execute(
        sa.update(_keys)
        .where(_keys.c.site.is_not(None), _keys.c.revoked_at.is_(None))
        .values(revoked_at=time.time())
    )
    op.drop_index("ix_jobs_site_created", "jobs")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("site")
    # SQLite drops a column by copying the table, and reflection does not see AUTOINCREMENT.
    with op.batch_alter_table("api_keys", table_kwargs={"sqlite_autoincrement": True}) as batch:
        batch.drop_column("site")
