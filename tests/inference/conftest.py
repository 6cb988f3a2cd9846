"""The inference app on a tiny policy, talking to the real memory app in-process."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from expres.clients.sdk import MemoryClient
from expres.clients.sdk.testing import in_process_client
from expres.services.inference.config import InferenceSettings
from expres.services.inference.main import create_app
from expres.services.policy.embedded import EmbeddedPolicy, load_policy
from tests.support.memory import asgi_memory_client, memory_app
from tests.support.policy import make_tiny_checkpoint

AppFactory = Callable[..., TestClient]


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_checkpoint(tmp_path_factory.mktemp("checkpoint") / "tiny")


@pytest.fixture
def policy(tiny_checkpoint: Path) -> EmbeddedPolicy:
    return load_policy(tiny_checkpoint)


@pytest.fixture
def memory(tmp_path: Path) -> Iterator[TestClient]:
    """The memory app with its lifespan running; `.app` is what the inference service calls."""
    with TestClient(memory_app(tmp_path / "memory")) as client:
        yield client


@pytest.fixture
def registry(memory: TestClient) -> MemoryClient:
    """A sync SDK client of the in-process memory app, to publish adapters and inspect what was stored."""
    return MemoryClient(http_client=in_process_client(memory))


@pytest.fixture
def make_inference(tmp_path: Path, memory: TestClient, policy: EmbeddedPolicy) -> Iterator[AppFactory]:
    opened: list[TestClient] = []

    def make(
        memory_client: Any = None, inference_policy: EmbeddedPolicy | None = None, **settings: Any
    ) -> TestClient:
        # Direct activation unless a test asks for canaries (tests/inference/test_sites.py does), and
        # chunks the policy's own unless a test asks for steering.
        values: dict[str, Any] = {
            "data_dir": tmp_path / "inference",
            "adapter_poll_s": 3600.0,
            "canary": False,
            "steering": "off",  # tests/inference/test_steering.py asks for it
        }
        values.update(settings)
        app = create_app(
            InferenceSettings(**values),
            policy=inference_policy or policy,
            memory_client=memory_client or asgi_memory_client(memory.app),
        )
        client = TestClient(app)
        client.__enter__()
        opened.append(client)
        return client

    yield make
    for client in opened:
        client.__exit__(None, None, None)


@pytest.fixture
def inference(make_inference: AppFactory) -> TestClient:
    return make_inference()
