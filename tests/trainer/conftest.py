"""A tiny policy and the real memory app in-process (tests/support/trainer.py stores episodes in it)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from expres.clients.sdk import MemoryClient
from expres.clients.sdk.testing import in_process_client
from expres.services.policy.embedded import EmbeddedPolicy, load_policy
from tests.support.memory import memory_app
from tests.support.policy import make_tiny_checkpoint
from tests.support.trainer import RecordingReporter


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_checkpoint(tmp_path_factory.mktemp("checkpoint") / "tiny")


@pytest.fixture
def policy(tiny_checkpoint: Path) -> EmbeddedPolicy:
    return load_policy(tiny_checkpoint)


@pytest.fixture
def memory_test_client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(memory_app(tmp_path / "memory", success_capacity=200, failure_capacity=200)) as client:
        yield client


@pytest.fixture
def memory(memory_test_client: TestClient) -> MemoryClient:
    return MemoryClient(http_client=in_process_client(memory_test_client))


@pytest.fixture
def reporter() -> RecordingReporter:
    return RecordingReporter()
