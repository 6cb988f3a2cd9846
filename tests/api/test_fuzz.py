"""Property-based API tests: schemathesis generates requests from each service's own OpenAPI document and
sends them in process (no sockets); every answer must be a declared status with the declared content type
and body schema, and never a server error. A fixed seed and a bounded count keep the suite's budget;
`pytest -m fuzz` runs the long version (EXPRES_FUZZ_EXAMPLES per operation, default 1000)."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)

from expres.services.inference.config import InferenceSettings
from expres.services.inference.main import create_app as create_inference_app
from expres.services.policy.embedded import load_policy
from expres.services.trainer.config import TrainerSettings
from expres.services.trainer.main import create_app as create_trainer_app
from tests.support.memory import asgi_memory_client, memory_app
from tests.support.policy import make_tiny_checkpoint
from tests.support.waiting import wait_for

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


def _budget(examples: int, derandomize: bool) -> settings:
    return settings(
        max_examples=examples,
        derandomize=derandomize,  # the suite's cases are the same every run: a CI failure reproduces here
        deadline=None,
        suppress_health_check=list(HealthCheck),
        database=None,
    )


FUZZ = _budget(25, derandomize=True)
# `pytest -m fuzz`: the long run, new random cases each time (the seed is printed on a failure).
LONG = _budget(int(os.environ.get("EXPRES_FUZZ_EXAMPLES", "1000")), derandomize=False)


# Built at import (schemathesis parametrizes from the schema at collection), without a policy: the
# schema needs none, and loading one here would charge every collection of the suite for it. The
# fixtures hand each app its policy and start it.
_DATA = Path(tempfile.mkdtemp(prefix="expres-fuzz-"))
MEMORY_APP = memory_app(_DATA / "memory")
memory = schemathesis.openapi.from_dict(MEMORY_APP.openapi())
INFERENCE_APP = create_inference_app(
    InferenceSettings(data_dir=_DATA / "inference", adapter_poll_s=3600.0),
    memory_client=asgi_memory_client(MEMORY_APP),
)
inference = schemathesis.openapi.from_dict(INFERENCE_APP.openapi())
# The trainer's HTTP face is its health and status app; its worker polls a memory URL nothing answers.
TRAINER_APP = create_trainer_app(TrainerSettings(data_dir=_DATA / "trainer", memory_url="http://127.0.0.1:9"))
trainer = schemathesis.openapi.from_dict(TRAINER_APP.openapi())


@pytest.fixture(scope="module")
def tiny_checkpoint() -> Path:
    return make_tiny_checkpoint(_DATA / "checkpoint")


def _wait_ready(client: TestClient) -> None:
    """The cases test a serving service, not its start-up (whose 503s are declared and tested elsewhere)."""
    wait_for(lambda: client.get("/readyz").status_code == 200, timeout=120.0, poll=0.1, what="readiness")


def _validate(case: schemathesis.Case, client: TestClient) -> None:
    """Send the case through the app's own TestClient (its lifespan already runs: one start for every
    case, and apps that call each other in process share one loop each) and check the answer."""
    kwargs = case.as_transport_kwargs(base_url="http://testserver")
    body = kwargs.pop("data", None)
    if isinstance(body, (bytes, str)):
        kwargs["content"] = body
    elif body is not None:
        kwargs["data"] = body
    if kwargs.get("files"):
        kwargs["files"] = [(field, _file_part(part)) for field, part in kwargs["files"]]
    cookies = kwargs.pop("cookies", None)
    if cookies:
        client.cookies.update(cookies)
    response = client.request(kwargs.pop("method"), kwargs.pop("url"), **kwargs)
    client.cookies.clear()
    response.request.read()  # a multipart body is a stream; the checks read what was sent
    # A not-ready /readyz answers its declared 503: that is its job, not a server error.
    excluded = [not_a_server_error] if case.path == "/readyz" else []
    case.validate_response(response, checks=[c for c in CHECKS if c not in excluded])


def _file_part(part: object) -> object:
    """requests' multipart parts allow any object as content; httpx wants bytes."""
    if isinstance(part, tuple) and len(part) >= 2 and not isinstance(part[1], (bytes, str)):
        return (part[0], str(part[1]).encode(), *part[2:])
    return part if isinstance(part, (bytes, str, tuple)) else str(part).encode()


@pytest.fixture(scope="module")
def memory_client() -> Iterator[TestClient]:
    with TestClient(MEMORY_APP) as client:  # the lifespan runs once for every case
        _wait_ready(client)
        yield client


@memory.parametrize()
@FUZZ
def test_memory_service(case: schemathesis.Case, memory_client: TestClient) -> None:
    _validate(case, memory_client)


@pytest.fixture(scope="module")
def inference_client(memory_client: TestClient, tiny_checkpoint: Path) -> Iterator[TestClient]:
    INFERENCE_APP.state.policy = load_policy(tiny_checkpoint)
    with TestClient(INFERENCE_APP) as client:  # memory's lifespan runs first: inference calls it
        _wait_ready(client)
        yield client


@inference.parametrize()
@FUZZ
def test_inference_service(case: schemathesis.Case, inference_client: TestClient) -> None:
    _validate(case, inference_client)


@pytest.fixture(scope="module")
def trainer_client(tiny_checkpoint: Path) -> Iterator[TestClient]:
    TRAINER_APP.state.policy = load_policy(tiny_checkpoint)
    with TestClient(TRAINER_APP) as client:
        yield client


@trainer.parametrize()
@FUZZ
def test_trainer_service(case: schemathesis.Case, trainer_client: TestClient) -> None:
    _validate(case, trainer_client)


@pytest.mark.fuzz
@memory.parametrize()
@LONG
def test_memory_service_long(case: schemathesis.Case, memory_client: TestClient) -> None:
    _validate(case, memory_client)


@pytest.mark.fuzz
@inference.parametrize()
@LONG
def test_inference_service_long(case: schemathesis.Case, inference_client: TestClient) -> None:
    _validate(case, inference_client)


@pytest.mark.fuzz
@trainer.parametrize()
@LONG
def test_trainer_service_long(case: schemathesis.Case, trainer_client: TestClient) -> None:
    _validate(case, trainer_client)
