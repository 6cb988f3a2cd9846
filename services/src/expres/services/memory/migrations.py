"""Schema revisions of the memory's database (Alembic), on SQLite and PostgreSQL alike.

At start-up the memory service calls `ensure_schema`: an empty database is created at the newest
revision (nothing to lose); a database at the newest revision opens; anything else is refused with a
message saying what to do, so a service never writes into a schema it does not know. An older
database is upgraded only on purpose, by `expres db upgrade` (`upgrade`), because with several replicas
on one PostgreSQL the operator, not whichever replica starts first, decides when the schema changes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine, inspect

from expres.services.memory.db import MIGRATION_LOCK, lock_transaction

_SCRIPTS = Path(__file__).with_name("schema_migrations")
# Revision of the stores that `metadata.create_all` made before migrations existed.
_UNVERSIONED_REVISION = "0001"


class SchemaError(RuntimeError):
    """The database's schema revision is not the one this version of ExpReS runs on."""


@dataclass(frozen=True)
class SchemaState:
    current: str | None  # None: an empty database
    head: str
    unversioned: bool  # tables from before migrations, no alembic_version

    @property
    def at_head(self) -> bool:
        return self.current == self.head


def _config(connection: Connection) -> Config:
    config = Config()
    config.set_main_option("script_location", str(_SCRIPTS))
    config.attributes["connection"] = connection
    return config


def _scripts() -> ScriptDirectory:
    config = Config()
    config.set_main_option("script_location", str(_SCRIPTS))
    return ScriptDirectory.from_config(config)


def head_revision() -> str:
    head = _scripts().get_current_head()
    assert head is not None, "the migrations directory has no revision"
    return head


def _state(connection: Connection) -> SchemaState:
    current = MigrationContext.configure(connection).get_current_revision()
    unversioned = current is None and inspect(connection).has_table("experiences")
    return SchemaState(_UNVERSIONED_REVISION if unversioned else current, head_revision(), unversioned)


def schema_state(engine: Engine) -> SchemaState:
    with engine.connect() as connection:
        return _state(connection)


def _known(revision: str) -> bool:
    try:
        return _scripts().get_revision(revision) is not None
    except Exception:  # alembic raises its own errors for malformed or unknown ids
        return False


def ensure_schema(engine: Engine, where: str) -> SchemaState:
    """Creates an empty database at the head revision, opens one at head, refuses any other."""
    with engine.begin() as connection:
        lock_transaction(connection, MIGRATION_LOCK)
        state = _state(connection)
        if state.current is None:
            command.upgrade(_config(connection), "head")
            return _state(connection)
    if state.at_head:
        return state
    if not _known(state.current or ""):
        raise SchemaError(
            f"database_url: the database at {where} is at schema revision {state.current!r}, which this "
            f"version of ExpReS does not know (written by a newer version?); it runs on {state.head!r}. "
            "Run the version that wrote it, or point EXPRES_DATABASE_URL / EXPRES_DATA_DIR elsewhere."
        )
    label = (
        "no revision (made before migrations, = 0001)" if state.unversioned else f"revision {state.current!r}"
    )
    raise SchemaError(
        f"database_url: the database at {where} is at {label}; this version runs on {state.head!r}. "
        "Back it up, then run `expres db upgrade` (same EXPRES_DATA_DIR / EXPRES_DATABASE_URL)."
    )


def upgrade(engine: Engine) -> tuple[SchemaState, SchemaState]:
    """Applies every missing revision (stamping a pre-migration store as 0001 first); (before, after)."""
    with engine.begin() as connection:
        lock_transaction(connection, MIGRATION_LOCK)
        before = _state(connection)
        if before.current is not None and not _known(before.current):
            raise SchemaError(
                f"the database is at schema revision {before.current!r}, unknown to this version "
                f"(head {before.head!r}); nothing was changed"
            )
        config = _config(connection)
        if before.unversioned:
            command.stamp(config, _UNVERSIONED_REVISION)
        command.upgrade(config, "head")
        return before, _state(connection)
