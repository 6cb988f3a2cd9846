"""The real memory and inference apps wired together in-process (the inference-client and dataset import
tests): the inference app's memory client reaches the memory app through `httpx.ASGITransport`."""

from __future__ import annotations

from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager, contextmanager
from pathlib import Path
from typing import Any

import httpx
from fastapi.testclient import TestClient

from expres.clients.sdk import AsyncMemoryClient
from expres.services.inference.config import InferenceSettings
from expres.services.inference.main import create_app as create_inference_app
from expres.services.policy.embedded import EmbeddedPolicy
from tests.support.memory import memory_app

IMAGE_SIZE = 32


def in_process_apps(data_dir: Path, policy: EmbeddedPolicy, **settings: Any) -> tuple[Any, Any]:
    """The memory app (embeddings of the policy's dimension) and the inference app calling it, neither
    started."""
    memory = memory_app(data_dir, embedding_dim=policy.embed_dim, **settings)
    memory_client = AsyncMemoryClient(
        http_client=httpx.AsyncClient(transport=httpx.ASGITransport(app=memory), base_url="http://memory"),
        api_key=settings.get("api_key"),
    )
    inference_settings = InferenceSettings(
        data_dir=data_dir, image_size=IMAGE_SIZE, auto_adapt=False, **settings
    )
    inference = create_inference_app(inference_settings, policy=policy, memory_client=memory_client)
    return memory, inference


@asynccontextmanager
async def running_services(
    data_dir: Path, policy: EmbeddedPolicy, **settings: Any
) -> AsyncIterator[httpx.AsyncClient]:
    """An httpx.AsyncClient to the inference app, both apps' lifespans running."""
    memory, inference = in_process_apps(data_dir, policy, **settings)
    async with memory.router.lifespan_context(memory), inference.router.lifespan_context(inference):
        transport = httpx.ASGITransport(app=inference)
        async with httpx.AsyncClient(transport=transport, base_url="http://inference") as http:
            yield http


@contextmanager
def running_services_sync(data_dir: Path, policy: EmbeddedPolicy, **settings: Any) -> Iterator[TestClient]:
    """A TestClient of the inference app (wrap it with `in_process_client`), both lifespans running."""
    memory, inference = in_process_apps(data_dir, policy, **settings)
    with TestClient(memory), TestClient(inference) as app_client:
        yield app_client
