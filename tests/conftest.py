"""Suite-wide fixtures: the throw-away PostgreSQL cluster that the memory suite's second backend uses."""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import itertools
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from types import ModuleType
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from expres.clients.pg_cluster import PostgresCluster


class MutantsAlias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Under `mutmut run`: `expres.services.x` is the module `services.x` of mutmut's mutants/ copy.

    mutmut copies the folders into mutants/ and imports them by their folder names (it knows only the
    `.`/`src` layouts), while the code imports them by the namespace they install under
    (`expres.services`, pyproject's package-dir). This finder, first on the meta path, hands out the
    mutants' module object for the namespaced name, so a mutant is what the tests run and mutmut sees
    the module names it wrote. Installed only when mutmut is the process running pytest.
    """

    FOLDERS = ("schemas", "clients", "services")

    def __init__(self) -> None:
        self._found: dict[str, tuple[ModuleType, importlib.machinery.ModuleSpec | None]] = {}

    def find_spec(
        self, fullname: str, path: Sequence[str] | None = None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        namespace, _, name = fullname.partition(".")
        if namespace != "expres" or name.split(".")[0] not in self.FOLDERS:
            return None
        module = importlib.import_module(name)
        self._found[fullname] = (module, module.__spec__)
        return importlib.machinery.ModuleSpec(fullname, self, is_package=hasattr(module, "__path__"))

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        return self._found[spec.name][0]

    def exec_module(self, module: ModuleType) -> None:
        # The machinery set __spec__ to the alias's spec: give the module its own back.
        assert module.__spec__ is not None
        module.__spec__ = self._found.pop(module.__spec__.name)[1]


if "mutmut" in sys.modules:
    sys.meta_path.insert(0, MutantsAlias())

# scripts/test.sh (the README's test command, and so CI) sets it: there a missing PostgreSQL is a
# failure, not a skip, so the second backend cannot silently drop out of the suite.
REQUIRE_POSTGRES = os.environ.get("EXPRES_TEST_POSTGRES") == "require"


@pytest.fixture(scope="session")
def postgres_cluster() -> Iterator[PostgresCluster]:
    # Imported here, not above: under mutmut the alias above must be in place before any of our imports.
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
