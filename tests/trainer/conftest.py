"""A tiny policy and the real memory app in-process, with a few stored episodes to adapt on."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from expres.clients.sdk import MemoryClient
from expres.clients.sdk.testing import in_process_client
from expres.services.policy.embedded import EmbeddedPolicy, load_policy
from tests.inference.support import CHUNK, INSTRUCTION, STATE_DIM, make_tiny_checkpoint, memory_app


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


def store_episodes(
    memory: MemoryClient,
    policy: EmbeddedPolicy,
    successes: int,
    failures: int,
    steps: int = 3,
    seed: int = 0,
    task: str = "cube",
    source: str | None = None,
) -> list[str]:
    """Episodes of `steps` experiences each, embeddings clustered per episode; returns their ids.
    Successes are demonstrations and failures the robot's, unless `source` names one for all."""
    rng = np.random.default_rng(seed)
    items: list[dict[str, Any]] = []
    episodes = []
    for index in range(successes + failures):
        success = index < successes
        episode = f"{task}-{seed}-{'s' if success else 'f'}{index}"
        episodes.append(episode)
        centre = rng.normal(size=policy.embed_dim)
        for step in range(steps):
            embedding = centre + 0.1 * rng.normal(size=policy.embed_dim)
            chunk = rng.uniform(-0.05, 0.05, size=(CHUNK, 7))
            chunk[:, 6] = 1.0
            items.append(
                {
                    "embedding": (embedding / np.linalg.norm(embedding)).tolist(),
                    "encoder_id": policy.encoder_id,
                    "instruction": INSTRUCTION,
                    "instruction_tokens": policy.tokenize(INSTRUCTION),
                    "task": task,
                    "domain": "target",
                    "episode_id": episode,
                    "step_index": step * 4,
                    "action_chunk": chunk.tolist(),
                    "state": rng.normal(size=STATE_DIM).tolist(),
                    "success": success,
                    "source": source or ("demonstration" if success else "policy"),
                }
            )
    memory.insert_experiences(items)
    return episodes


class RecordingReporter:
    def __init__(self, stop_after: int | None = None) -> None:
        self.stages: list[tuple[str, int, int]] = []
        self.values: dict[str, Any] = {}
        self.stop_after = stop_after

    def stage(self, message: str, step: int = 0, total: int = 0) -> None:
        self.stages.append((message, step, total))

    def metrics(self, values: dict[str, Any], urgent: bool = False) -> None:
        self.values.update(values)

    def should_stop(self) -> bool:
        trained = [s for s in self.stages if s[0] == "training"]
        return self.stop_after is not None and len(trained) > self.stop_after


@pytest.fixture
def reporter() -> RecordingReporter:
    return RecordingReporter()


FAST = {"epochs": 1, "grad_accumulation": 2}
