"""Experiences' encoder-input frames, in a table of their own (`ExperienceIn.frame`).

One row per experience stored with its frame: the uint8 RGB pixels (height x width x 3, row-major),
deleted with the experience (the store does it in the same transaction; the foreign key cascades too).
Experiences stored before this revision have no frame.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-25
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

_ROW_ID = sa.BigInteger().with_variant(sa.Integer(), "sqlite")


def upgrade() -> None:
    op.create_table(
        "experience_frames",
        sa.Column(
            "experience_id",
            _ROW_ID,
            sa.ForeignKey("experiences.id", ondelete="CASCADE"),
            primary_key=True,
            autoincrement=False,
        ),
        sa.Column("height", sa.Integer(), nullable=False),
        sa.Column("width", sa.Integer(), nullable=False),
        sa.Column("pixels", sa.LargeBinary(), nullable=False),
    )


def downgrade() -> None:
    # The frames go; the experiences, their embeddings and labels stay.
    op.drop_table("experience_frames")
