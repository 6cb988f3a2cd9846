"""`expres serve memory` and `expres db upgrade|current` (argparse only at import; the handlers import
the rest)."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from expres.schemas import defaults
from expres.services.common.serve import add_serve_arguments

if TYPE_CHECKING:
    from expres.clients.cli import CommandTree


def _serve(args: argparse.Namespace) -> int:
    from expres.services.common.serve import run_service
    from expres.services.memory.config import MemorySettings
    from expres.services.memory.main import SERVICE, create_app

    return run_service(SERVICE, MemorySettings(), create_app, args)  # type: ignore[arg-type]


def _database_settings(args: argparse.Namespace):  # -> MemorySettings (imported lazily)
    from expres.services.memory.config import MemorySettings

    overrides = {"database_url": args.database_url} if args.database_url else {}
    return MemorySettings(**overrides)


def _db(args: argparse.Namespace) -> int:
    from expres.services.memory.db import create_store_engine
    from expres.services.memory.migrations import SchemaError, schema_state, upgrade

    settings = _database_settings(args)
    engine = create_store_engine(settings.store_url, settings.sqlite_synchronous)
    try:
        if args.db_action == "current":
            state = schema_state(engine)
            current = "empty" if state.current is None else state.current
            note = " (made before migrations)" if state.unversioned else ""
            print(f"schema revision: {current}{note}; this version runs on {state.head}")
            return 0 if state.at_head else 1
        try:
            before, after = upgrade(engine)
        except SchemaError as error:
            print(f"error: {error}")
            return 2
        start = "empty" if before.current is None else before.current
        verb = "already at" if before.at_head else f"upgraded from {start} to"
        print(f"schema revision: {verb} {after.current}")
        return 0
    finally:
        engine.dispose()


def register(tree: CommandTree) -> None:
    db = tree.command(
        "db",
        "the memory's database schema: `current` shows its revision, `upgrade` applies the missing "
        "migrations (EXPRES_DATABASE_URL, else the SQLite file of EXPRES_DATA_DIR)",
        _db,
    )
    db.add_argument("db_action", choices=("upgrade", "current"))
    db.add_argument("--database-url", help="SQLAlchemy URL; default: the memory service's setting")
    serve = tree.serve(
        "memory", "the memory service (experiences, retrieval, batches, jobs, adapters)", _serve
    )
    add_serve_arguments(serve, defaults.MEMORY_PORT)
