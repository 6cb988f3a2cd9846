"""Small stores and experiences for the memory tests (dimension 8, tiny buffers), on both backends.

Every test of this directory runs twice: on SQLite (the embedded default: EXPRES_DATABASE_URL unset,
the file in the test's data directory) and on a fresh database of the session's PostgreSQL cluster
(EXPRES_DATABASE_URL set, so every MemorySettings the test builds, in process or in a child service,
uses it). A test about the SQLite file itself says so with `@pytest.mark.sqlite_only`. The experiences,
`basis` vectors and DIM come from tests/support/memory.py (the replica tests use them too)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import Engine

from expres.schemas.memory import ExperienceIn
from expres.services.memory.config import MemorySettings
from expres.services.memory.db import create_store_engine
from expres.services.memory.migrations import ensure_schema
from expres.services.memory.store import ExperienceStore
from tests.support.memory import DIM, experience_payload, select_backend


@pytest.fixture(autouse=True, params=["sqlite", "postgresql"])
def database_url(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str | None:
    """The backend of this run of the test: None for SQLite, else the PostgreSQL database's URL."""
    return select_backend(request, monkeypatch)


@pytest.fixture
def make_engine(database_url: str | None, tmp_path: Path) -> Callable[[str], Engine]:
    """An engine on the test's database with the schema (`name`: the SQLite file; on PostgreSQL every
    name is the test's one database, so a second engine is the same database after a restart)."""
    engines: list[Engine] = []

    def make(name: str = "memory.sqlite3") -> Engine:
        url = database_url or f"sqlite:///{tmp_path / name}"
        engine = create_store_engine(url)
        ensure_schema(engine, url)
        engines.append(engine)
        return engine

    yield make  # type: ignore[misc]
    for engine in engines:
        engine.dispose()


@pytest.fixture
def make_item() -> Callable[..., ExperienceIn]:
    rng = np.random.default_rng(1234)

    def make(embedding: list[float] | None = None, **overrides: Any) -> ExperienceIn:
        vector = embedding if embedding is not None else rng.normal(size=DIM).tolist()
        return ExperienceIn(**experience_payload(vector, **overrides))

    return make


@pytest.fixture
def make_store(tmp_path: Path) -> Callable[..., ExperienceStore]:
    opened: list[ExperienceStore] = []

    def make(**settings: Any) -> ExperienceStore:
        values = {"data_dir": tmp_path, "embedding_dim": DIM, "success_capacity": 5, "failure_capacity": 4}
        values.update(settings)
        store = ExperienceStore.open(MemorySettings(**values))
        opened.append(store)
        return store

    yield make  # type: ignore[misc]
    for store in opened:
        store.close()
