"""Suite-wide fixtures: the throw-away PostgreSQL cluster that the memory suite's second backend uses."""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from expres.clients.pg_cluster import PostgresCluster


# scripts/test.sh (the README's test command, and so CI) sets it: there a missing PostgreSQL is a
# failure, not a skip, so the second backend cannot silently drop out of the suite.
REQUIRE_POSTGRES = os.environ.get("EXPRES_TEST_POSTGRES") == "require"


@pytest.fixture(scope="session")
def postgres_cluster() -> Iterator[PostgresCluster]:
    from expres.clients.pg_cluster import PostgresCluster, PostgresUnavailable

    cluster = PostgresCluster(durable=False)
    try:
        cluster.start()
    except PostgresUnavailable as error:
        cluster.stop()
        if REQUIRE_POSTGRES:
            pytest.fail(f"EXPRES_TEST_POSTGRES=require but PostgreSQL cannot start: {error}")
        pytest.skip(f"PostgreSQL unavailable: {error}")
    yield cluster
    cluster.stop()


@pytest.fixture(scope="session")
def new_postgres_database(postgres_cluster: PostgresCluster) -> Callable[[], str]:
    """A fresh empty database per call (its SQLAlchemy URL): tests never see each other's rows."""
    counter = itertools.count()

    def create() -> str:
        return postgres_cluster.create_database(f"t{os.getpid()}_{next(counter)}")

    return create
