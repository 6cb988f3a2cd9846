"""The SQLite schema (SQLAlchemy Core) and the engine with the durability pragmas.

SQLite is the source of truth; the vector index is rebuilt from it at start-up. WAL lets readers run
while one writer commits; `synchronous=FULL` makes a commit durable before it is acknowledged.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import (
    Boolean,
    Column,
    Engine,
    Float,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Table,
    Text,
    create_engine,
    event,
)
from sqlalchemy.pool import StaticPool

metadata = MetaData()

experiences = Table(
    "experiences",
    metadata,
    # AUTOINCREMENT: ids are never reused after deletes, so id order is insertion order (FIFO).
    Column("id", Integer, primary_key=True),
    Column("encoder_id", String(200), nullable=False),
    Column("embedding", LargeBinary, nullable=False),
    Column("instruction", Text, nullable=False),
    Column("instruction_tokens", LargeBinary, nullable=False),  # int32 little-endian
    Column("task", String(200), nullable=False),
    Column("domain", String(200), nullable=False),
    Column("episode_id", String(200), nullable=False),
    Column("step_index", Integer, nullable=False),
    Column("action_chunk", LargeBinary, nullable=False),  # float32 H x 7, row-major
    Column("state", LargeBinary, nullable=True),  # float32
    Column("success", Boolean, nullable=False),
    Column("source", String(20), nullable=False),
    Column("cycle", Integer, nullable=False),
    Column("created_at", Float, nullable=False),  # unix seconds
    Column("archived", Boolean, nullable=False, default=False),
    Column("archived_at", Float, nullable=True),
    Index("ix_experiences_buffer", "success", "archived", "id"),
    Index("ix_experiences_episode", "episode_id"),
    Index("ix_experiences_task", "task"),
    Index("ix_experiences_cycle", "cycle"),
    sqlite_autoincrement=True,
)

# Small persistent facts: encoder id, embedding dimension, cycle counter, active adapter.
store_meta = Table(
    "store_meta",
    metadata,
    Column("key", String(100), primary_key=True),
    Column("value", Text, nullable=False),
)

jobs = Table(
    "jobs",
    metadata,
    Column("id", String(32), primary_key=True),
    Column("state", String(20), nullable=False),
    Column("spec", Text, nullable=False),  # JSON
    Column("progress", Text, nullable=False),  # JSON
    Column("metrics", Text, nullable=False),  # JSON
    Column("result", Text, nullable=True),  # JSON
    Column("error", Text, nullable=True),
    Column("worker_id", String(200), nullable=True),
    Column("lease_s", Float, nullable=True),
    Column("lease_expires_at", Float, nullable=True),
    Column("attempts", Integer, nullable=False, default=0),
    Column("max_attempts", Integer, nullable=False),
    Column("created_at", Float, nullable=False),
    Column("started_at", Float, nullable=True),
    Column("finished_at", Float, nullable=True),
    Column("updated_at", Float, nullable=False),
    Index("ix_jobs_state_created", "state", "created_at"),
)

adapters = Table(
    "adapters",
    metadata,
    Column("id", String(32), primary_key=True),
    Column("metadata", Text, nullable=False),  # JSON of AdapterMetadata
    Column("files", Text, nullable=False),  # JSON list of {name, size_bytes, sha256}
    Column("created_at", Float, nullable=False),
)

_SYNCHRONOUS_MODES = frozenset({"OFF", "NORMAL", "FULL", "EXTRA"})


def create_store_engine(db_path: Path | None, synchronous: str = "FULL") -> Engine:
    """An engine on `db_path` (None: a private in-memory database, for tests) with the tables created."""
    if synchronous not in _SYNCHRONOUS_MODES:
        raise ValueError(f"synchronous: expected one of {sorted(_SYNCHRONOUS_MODES)}, got {synchronous!r}")
    if db_path is None:
        # One shared connection: each new connection to `sqlite://` would be a different empty database.
        engine = create_engine("sqlite://", connect_args={"check_same_thread": False}, poolclass=StaticPool)
    else:
        db_path.parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            f"sqlite:///{db_path}",
            connect_args={"check_same_thread": False, "timeout": 30},
            pool_size=8,
            max_overflow=8,
        )

    @event.listens_for(engine, "connect")
    def _set_pragmas(connection: Any, _: Any) -> None:
        cursor = connection.cursor()
        if db_path is not None:
            cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute(f"PRAGMA synchronous={synchronous}")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.close()

    metadata.create_all(engine)
    return engine
