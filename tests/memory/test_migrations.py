"""The schema is owned by the Alembic migrations, on both backends: a fresh database is created at the
head revision and equals the tables the code uses; anything else is refused at start-up with what to
do, and `expres db upgrade` brings an older store (one made before migrations included) to the head."""

from __future__ import annotations

import json

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import delete, func, insert, inspect, select, text

from expres.clients.cli import main as expres
from expres.services.memory.db import (
    SITE_ADAPTERS_KEY,
    adapters,
    create_store_engine,
    experience_frames,
    experiences,
    metadata,
    store_meta,
)
from expres.services.memory.migrations import (
    SchemaError,
    _config,
    ensure_schema,
    head_revision,
    schema_state,
    upgrade,
)
from tests.support.memory import DIM


@pytest.fixture
def url(database_url, tmp_path) -> str:
    # The file the memory service of the test's data directory opens (make_store's).
    return database_url or f"sqlite:///{tmp_path / 'memory' / 'memory.sqlite3'}"


@pytest.fixture
def engine(url):
    engine = create_store_engine(url)
    yield engine
    engine.dispose()


def test_a_fresh_database_is_created_at_head_and_matches_the_code_tables(engine, url):
    assert schema_state(engine).current is None
    state = ensure_schema(engine, url)
    assert (state.current, state.at_head) == (head_revision(), True)
    with engine.connect() as connection:
        differences = compare_metadata(MigrationContext.configure(connection), metadata)
    assert differences == []
    assert ensure_schema(engine, url).at_head  # opening again changes nothing


def _legacy_store(engine) -> None:
    """A store as `create_all` made it before migrations: revision 0001's tables, no alembic_version."""
    later = {"experience_changes", "api_keys", "audit_log", "experience_frames"}  # 0002, 0004, 0006
    tables = [table for name, table in metadata.tables.items() if name not in later]
    metadata.create_all(engine, tables=tables)
    with engine.begin() as connection:
        _drop_later_job_columns(connection)
        connection.execute(insert(store_meta).values(key="cycle", value="7"))


def _drop_later_job_columns(connection) -> None:
    """What revision 0005 added to the jobs table, gone again (as in a store of an earlier release)."""
    connection.execute(text("DROP INDEX ix_jobs_site_created"))
    connection.execute(text("ALTER TABLE jobs DROP COLUMN site"))


def test_a_store_made_before_migrations_is_refused_until_upgraded_and_keeps_its_rows(engine, url):
    _legacy_store(engine)
    with pytest.raises(SchemaError) as refused:
        ensure_schema(engine, url)
    assert "made before migrations" in str(refused.value) and "expres db upgrade" in str(refused.value)
    before, after = upgrade(engine)
    assert (before.current, before.unversioned, after.current) == ("0001", True, head_revision())
    assert ensure_schema(engine, url).at_head
    with engine.connect() as connection:
        assert (
            connection.execute(select(store_meta.c.value).where(store_meta.c.key == "cycle")).scalar() == "7"
        )
        assert connection.execute(select(experiences.c.id)).first() is None


def test_an_older_revision_is_refused_and_the_command_upgrades_it(engine, url, monkeypatch, capsys):
    ensure_schema(engine, url)
    with engine.begin() as connection:  # back to 0001, as a store of the previous release
        for later in ("experience_frames", "experience_changes", "api_keys", "audit_log"):
            connection.execute(text(f"DROP TABLE {later}"))
        _drop_later_job_columns(connection)
        connection.execute(text("UPDATE alembic_version SET version_num = '0001'"))
    with pytest.raises(SchemaError) as refused:
        ensure_schema(engine, url)
    assert "revision '0001'" in str(refused.value) and "expres db upgrade" in str(refused.value)
    assert expres(["db", "current", "--database-url", url]) == 1
    assert expres(["db", "upgrade", "--database-url", url]) == 0
    assert f"upgraded from 0001 to {head_revision()}" in capsys.readouterr().out
    assert expres(["db", "current", "--database-url", url]) == 0
    assert ensure_schema(engine, url).at_head


def test_an_unknown_revision_is_refused_and_never_changed(engine, url, make_store):
    ensure_schema(engine, url)
    with engine.begin() as connection:  # written by a newer version
        connection.execute(text("UPDATE alembic_version SET version_num = '0099'"))
    with pytest.raises(SchemaError) as refused:
        ensure_schema(engine, url)
    assert "'0099', which this version of ExpReS does not know" in str(refused.value)
    with pytest.raises(SchemaError):
        upgrade(engine)
    assert schema_state(engine).current == "0099"
    with pytest.raises(SchemaError):  # and the service refuses to start on it
        make_store(embedding_dim=DIM)


@pytest.mark.parametrize("url", ["postgresql://u@h/db", "mysql://u@h/db", "sqlite://", "memory.sqlite3"])
def test_database_urls_other_than_the_two_backends_are_refused_naming_the_setting(url, tmp_path):
    """`postgresql://` alone would select psycopg2, which is not installed: `+psycopg` is required."""
    from pydantic import ValidationError

    from expres.services.memory.config import MemorySettings

    with pytest.raises(ValidationError) as refused:
        MemorySettings(data_dir=tmp_path, database_url=url)
    assert refused.value.errors()[0]["loc"] == ("database_url",)


def test_upgrading_to_sites_moves_the_active_adapter_under_its_site_and_back(engine, url):
    ensure_schema(engine, url)
    with engine.begin() as connection:  # a 0002 store whose one active adapter predates sites
        command.downgrade(_config(connection), "0002")
    with engine.begin() as connection:
        for adapter_id, meta in (("old", {}), ("sited", {"site": "kitchen"})):
            connection.execute(
                insert(adapters).values(id=adapter_id, metadata=json.dumps(meta), files="[]", created_at=1.0)
            )
        connection.execute(
            insert(store_meta).values(
                key="active_adapter", value=json.dumps({"id": "old", "activated_at": 5.0})
            )
        )
    upgrade(engine)
    with engine.connect() as connection:
        rows = dict(connection.execute(select(store_meta.c.key, store_meta.c.value)).all())
    assert "active_adapter" not in rows
    assert json.loads(rows[SITE_ADAPTERS_KEY]) == {"deployment": {"id": "old", "activated_at": 5.0}}
    with engine.begin() as connection:
        command.downgrade(_config(connection), "0002")
    with engine.connect() as connection:
        rows = dict(connection.execute(select(store_meta.c.key, store_meta.c.value)).all())
    assert SITE_ADAPTERS_KEY not in rows
    assert json.loads(rows["active_adapter"]) == {"id": "old", "activated_at": 5.0}


def test_upgrading_to_site_bound_keys_gives_jobs_their_site_and_keeps_every_row(engine, url):
    ensure_schema(engine, url)
    with engine.begin() as connection:  # a 0004 store with jobs of two sites and a key
        command.downgrade(_config(connection), "0004")
    with engine.begin() as connection:
        for job_id, spec in (("j1", {"site": "kitchen"}), ("j2", {"site": "lab"}), ("j3", {})):
            connection.execute(
                text(
                    "INSERT INTO jobs (id, state, spec, progress, metrics, attempts, max_attempts, "
                    "created_at, updated_at) VALUES (:id, 'queued', :spec, '{}', '{}', 0, 3, 1.0, 1.0)"
                ),
                {"id": job_id, "spec": json.dumps(spec)},
            )
        connection.execute(
            text(
                "INSERT INTO api_keys (name, role, key_sha256, prefix, created_at) "
                "VALUES ('arm-1', 'robot', :digest, 'expres_abc', 1.0)"
            ),
            {"digest": "d" * 64},
        )
    upgrade(engine)
    with engine.connect() as connection:
        sites = dict(connection.execute(text("SELECT id, site FROM jobs")).all())
        keys = connection.execute(text("SELECT name, role, site FROM api_keys")).all()
    assert sites == {"j1": "kitchen", "j2": "lab", "j3": "deployment"}  # where the trainer took j3
    assert [tuple(row) for row in keys] == [("arm-1", "robot", None)]
    with engine.begin() as connection:  # a robot bound to a site, which 0004 cannot express
        connection.execute(
            text(
                "INSERT INTO api_keys (name, role, key_sha256, prefix, created_at, site) "
                "VALUES ('arm-2', 'robot', :digest, 'expres_def', 2.0, 'lab')"
            ),
            {"digest": "e" * 64},
        )
        command.downgrade(_config(connection), "0004")
    with engine.connect() as connection:
        assert connection.execute(text("SELECT count(*) FROM jobs")).scalar() == 3
        revoked = dict(connection.execute(text("SELECT name, revoked_at FROM api_keys")).all())
    # The bound key is revoked rather than left to act for every site; the unbound one is untouched.
    assert revoked["arm-1"] is None and revoked["arm-2"] is not None
    if engine.dialect.name == "sqlite":  # dropping a column copied the table: ids must stay never reused
        with engine.connect() as connection:
            ddl = connection.execute(text("SELECT sql FROM sqlite_master WHERE name = 'api_keys'")).scalar()
        assert "AUTOINCREMENT" in ddl


def _experience_row(episode_id: str) -> dict[str, object]:
    return {
        "encoder_id": "enc",
        "embedding": b"\x00" * 4 * DIM,
        "instruction": "put the mug on the plate",
        "instruction_tokens": b"",
        "task": "mug",
        "domain": "target",
        "episode_id": episode_id,
        "step_index": 0,
        "action_chunk": b"\x00" * 28,
        "success": True,
        "source": "policy",
        "cycle": 0,
        "created_at": 1.0,
        "archived": False,
    }


def test_upgrading_to_frames_adds_their_table_and_downgrading_drops_only_it(engine, url):
    ensure_schema(engine, url)
    with engine.begin() as connection:
        command.downgrade(_config(connection), "0005")
    assert not inspect(engine).has_table("experience_frames")
    with engine.begin() as connection:  # an experience stored before frames were kept
        connection.execute(insert(experiences).values(_experience_row("old")))
    before, after = upgrade(engine)
    assert (before.current, after.current) == ("0005", head_revision())
    assert inspect(engine).has_table("experience_frames")
    with engine.begin() as connection:
        old = connection.execute(select(experiences.c.id)).scalar_one()
        new = connection.execute(
            insert(experiences).values(_experience_row("new")).returning(experiences.c.id)
        ).scalar_one()
        for experience_id in (old, new):
            connection.execute(
                insert(experience_frames).values(
                    experience_id=experience_id, height=8, width=8, pixels=bytes(8 * 8 * 3)
                )
            )
    with engine.begin() as connection:  # the database's own guarantee: a frame goes with its experience
        connection.execute(delete(experiences).where(experiences.c.id == new))
    with engine.connect() as connection:
        assert connection.execute(select(experience_frames.c.experience_id)).scalars().all() == [old]
    with engine.begin() as connection:
        command.downgrade(_config(connection), "0005")
    assert not inspect(engine).has_table("experience_frames")
    with engine.connect() as connection:
        assert connection.execute(select(func.count()).select_from(experiences)).scalar_one() == 1
