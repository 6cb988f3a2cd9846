"""Suite-wide fixtures: the throw-away PostgreSQL cluster of the memory suite's second backend, and the tiny
policy most suites test with."""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from expres.clients.pg_cluster import PostgresCluster
    from expres.services.policy.embedded import EmbeddedPolicy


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


@pytest.fixture
def tiny_checkpoint(tmp_path: Path) -> Path:
    """tests/support/policy.py's tiny checkpoint, fresh per test (a suite may override it with a
    longer-lived one, as the inference and trainer suites do)."""
    from tests.support.policy import make_tiny_checkpoint

    return make_tiny_checkpoint(tmp_path / "tiny")


@pytest.fixture
def tiny_policy(tiny_checkpoint: Path) -> EmbeddedPolicy:
    from expres.services.policy.embedded import load_policy

    return load_policy(tiny_checkpoint)
