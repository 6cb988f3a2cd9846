"""The memory's tables (SQLAlchemy Core) and the engine for either backend.

The database is the source of truth; each process's vector index is rebuilt from it at start-up.
SQLite (the embedded default, one file in the data directory): WAL lets readers run while one writer
commits, and `synchronous=FULL` makes a commit durable before it is acknowledged. PostgreSQL
(`EXPRES_DATABASE_URL=postgresql+psycopg://...`): shared by several memory replicas, which keep their
indexes current from `experience_changes` (services/src/expres/services/memory/replication.py). The schema itself is
owned by the Alembic migrations (services/src/expres/services/memory/migrations.py); these tables are what they create.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import (
    BigInteger,
    Boolean,
    Column,
    Connection,
    Engine,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Table,
    Text,
    create_engine,
    event,
    text,
)
from sqlalchemy.pool import StaticPool

metadata = MetaData()

# 64-bit ids on PostgreSQL; on SQLite the column must be exactly INTEGER to be the rowid alias.
_ROW_ID = BigInteger().with_variant(Integer, "sqlite")

experiences = Table(
    "experiences",
    metadata,
    # AUTOINCREMENT: ids are never reused after deletes, so id order is insertion order (FIFO).
    Column("id", _ROW_ID, primary_key=True),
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

# Each experience's encoder-input frame, when it was stored with one (migration 0006): uint8 RGB,
# row-major height x width x 3. A table of its own so that the rows the index, retrieval, listing and
# the change feed read stay as small as they are; only `ExperienceStore.frames` reads it. The store
# deletes an experience's frame in the transaction that deletes the experience; the cascade is the
# database's own guarantee of the same. A later migration that rebuilds `experiences` on SQLite (batch
# mode: copy, drop, rename) must keep these rows aside: with foreign keys on, the drop cascades here.
experience_frames = Table(
    "experience_frames",
    metadata,
    Column(
        "experience_id",
        _ROW_ID,
        ForeignKey("experiences.id", ondelete="CASCADE"),
        primary_key=True,
        autoincrement=False,
    ),
    Column("height", Integer, nullable=False),
    Column("width", Integer, nullable=False),
    Column("pixels", LargeBinary, nullable=False),
)

# The change feed of the buffers (PostgreSQL only; migration 0002): one row per experience inserted,
# archived or deleted, written in the same transaction. Writers hold one advisory lock until they
# commit, so `seq` order is commit order and a replica that has applied every seq <= s has missed nothing.
# What an index row needs of an experience (its vector and the metadata filters and summaries read).
SUMMARY_COLUMNS = (
    experiences.c.id,
    experiences.c.embedding,
    experiences.c.task,
    experiences.c.domain,
    experiences.c.source,
    experiences.c.episode_id,
    experiences.c.cycle,
    experiences.c.step_index,
    experiences.c.instruction,
)
ID_CHUNK = 1000  # ids per IN (...) query: well under SQLite's bound parameters limit

experience_changes = Table(
    "experience_changes",
    metadata,
    Column("seq", _ROW_ID, primary_key=True),
    Column("experience_id", BigInteger, nullable=False),
    Column("created_at", Float, nullable=False),
    sqlite_autoincrement=True,
)

# Small persistent facts: encoder id, embedding dimension, cycle counter, what serves at each site.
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
    Column("site", String(200), nullable=True),  # spec.site, a column so that a site's jobs page in SQL
    Index("ix_jobs_state_created", "state", "created_at"),
    Index("ix_jobs_site_created", "site", "created_at"),
)

adapters = Table(
    "adapters",
    metadata,
    Column("id", String(32), primary_key=True),
    Column("metadata", Text, nullable=False),  # JSON of AdapterMetadata
    Column("files", Text, nullable=False),  # JSON list of {name, size_bytes, sha256}
    Column("created_at", Float, nullable=False),
)

# API keys (migration 0004): only a SHA-256 of each key is kept; a revoked key keeps its row (and its
# name, which the audit trail refers to) with `revoked_at` set.
api_keys = Table(
    "api_keys",
    metadata,
    Column("id", _ROW_ID, primary_key=True),
    Column("name", String(100), nullable=False),
    Column("role", String(20), nullable=False),
    Column("key_sha256", String(64), nullable=False, unique=True),
    Column("prefix", String(20), nullable=False),
    Column("created_at", Float, nullable=False),
    Column("created_by", String(100), nullable=True),
    Column("revoked_at", Float, nullable=True),
    Column("site", String(200), nullable=True),  # a robot key's one site; null: every site
    Index("ix_api_keys_name", "name"),
    sqlite_autoincrement=True,
)

# The audit trail (migration 0004): every state-changing call, written before its answer is sent.
audit_log = Table(
    "audit_log",
    metadata,
    Column("id", _ROW_ID, primary_key=True),
    Column("at", Float, nullable=False),
    Column("service", String(40), nullable=False),
    Column("actor", String(100), nullable=False),
    Column("role", String(20), nullable=False),
    Column("via", String(100), nullable=True),
    Column("method", String(10), nullable=False),
    Column("path", String(1000), nullable=False),
    Column("status", Integer, nullable=False),
    Column("request_id", String(100), nullable=True),
    sqlite_autoincrement=True,
)

_SYNCHRONOUS_MODES = frozenset({"OFF", "NORMAL", "FULL", "EXTRA"})
IN_MEMORY_URL = "sqlite://"


def is_postgresql(engine: Engine) -> bool:
    return engine.dialect.name == "postgresql"


# Keys of the transaction-level advisory locks (PostgreSQL), one per thing that is serialised.
WRITE_LOCK = 0x45585052_57524954  # "EXPRWRIT": every write of experiences, archive and cycle counter
MIGRATION_LOCK = 0x45585052_4D494752  # "EXPRMIGR": schema migrations of replicas starting together
JOB_CREATION_LOCK = 0x45585052_4A4F4253  # "EXPRJOBS": the exclusive-job check and its insert
ADAPTER_LOCK = 0x45585052_41444150  # "EXPRADAP": the registry's one-per-job rule and the site map

# store_meta key of the adapter registry's per-site map (services/src/expres/services/memory/adapter_registry.py).
SITE_ADAPTERS_KEY = "site_adapters"


def lock_transaction(connection: Connection, key: int) -> None:
    """Holds `key` until the transaction ends (PostgreSQL); a no-op on SQLite, whose single writer
    and the process's own locks already serialise what this lock does across replicas."""
    if connection.dialect.name == "postgresql":
        connection.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": key})


def create_store_engine(url: str, synchronous: str = "FULL") -> Engine:
    """An engine on `url` (`sqlite://`: a private in-memory database, for tests); it creates no tables
    (the migrations do: services/src/expres/services/memory/migrations.py)."""
    if synchronous not in _SYNCHRONOUS_MODES:
        raise ValueError(f"synchronous: expected one of {sorted(_SYNCHRONOUS_MODES)}, got {synchronous!r}")
    if url.startswith("postgresql"):
        # pre_ping: a replica outlives a database restart without handing out dead connections.
        return create_engine(url, pool_size=8, max_overflow=8, pool_pre_ping=True)
    if not url.startswith("sqlite"):
        raise ValueError(f"database_url: expected sqlite:///PATH or postgresql+psycopg://..., got {url!r}")
    in_memory = url == IN_MEMORY_URL
    if in_memory:
        # One shared connection: each new connection to `sqlite://` would be a different empty database.
        engine = create_engine(url, connect_args={"check_same_thread": False}, poolclass=StaticPool)
    else:
        Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url, connect_args={"check_same_thread": False, "timeout": 30}, pool_size=8, max_overflow=8
        )

    @event.listens_for(engine, "connect")
    def _set_pragmas(connection: Any, _: Any) -> None:
        cursor = connection.cursor()
        if not in_memory:
            cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute(f"PRAGMA synchronous={synchronous}")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.close()

    return engine
