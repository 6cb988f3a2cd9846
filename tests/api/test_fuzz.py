"""Property-based API tests: schemathesis generates requests from each service's own OpenAPI document and
sends them in process (no sockets); every answer must be a declared status with the declared content type
and body schema, and never a server error. A fixed seed and a bounded count keep the suite's budget;
`pytest -m fuzz` runs thousands of cases (EXPRES_FUZZ_EXAMPLES)."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)
from schemathesis.python.asgi import ASGIClient

from tests.inference.support import asgi_memory_client, make_tiny_checkpoint, memory_app

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]
EXAMPLES = int(os.environ.get("EXPRES_FUZZ_EXAMPLES", "25"))
FUZZ = settings(
    max_examples=EXAMPLES,
    derandomize=True,  # the same cases every run: a failure in CI reproduces here
    deadline=None,
    suppress_health_check=list(HealthCheck),
    database=None,
)


# Built at import (schemathesis parametrizes from the schema at collection); started by the fixtures.
_DATA = Path(tempfile.mkdtemp(prefix="expres-fuzz-"))
MEMORY_APP = memory_app(_DATA / "memory")
memory = schemathesis.openapi.from_asgi("/openapi.json", MEMORY_APP)


@pytest.fixture(scope="module")
def memory_client() -> Iterator[ASGIClient]:
    with ASGIClient(MEMORY_APP) as client:  # the lifespan runs once for every case
        yield client


@memory.parametrize()
@FUZZ
def test_memory_service(case: schemathesis.Case, memory_client: ASGIClient) -> None:
    case.call_and_validate(session=memory_client, checks=CHECKS)
