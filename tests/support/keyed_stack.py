"""The three services in process with keys: an admin key, one issued key per role, and the inference
service and trainer talking to the memory with their own `service` keys (as a fleet runs them)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
from fastapi import FastAPI
from fastapi.testclient import TestClient

from expres.clients.sdk import AsyncMemoryClient, MemoryClient
from expres.clients.sdk.testing import in_process_client
from expres.schemas.auth import ROLES
from expres.services.common.auth import relay_headers
from expres.services.inference.config import InferenceSettings
from expres.services.inference.main import create_app as create_inference_app
from expres.services.policy.embedded import load_policy
from expres.services.trainer.config import TrainerSettings
from expres.services.trainer.main import create_app as create_trainer_app
from tests.support.memory import memory_app
from tests.support.policy import make_tiny_checkpoint

ADMIN_KEY = "bootstrap-admin-key-5e1f"


def bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@contextlib.contextmanager
def keyed_stack(root: Path) -> Iterator[dict[str, Any]]:
    """Yields `clients` (TestClients by service), `keys` (role -> key of `<role>-1`), `admin` (an SDK
    client with the admin key), `root` and `checkpoint`. Keys are looked up afresh on every call
    (`auth_cache_s` 0), so a revocation or a change shows at once."""
    checkpoint = make_tiny_checkpoint(root / "checkpoint")
    with contextlib.ExitStack() as opened:
        memory = opened.enter_context(
            TestClient(memory_app(root / "memory", api_key=ADMIN_KEY, auth_keys=True, auth_cache_s=0.0))
        )
        admin = MemoryClient(http_client=in_process_client(memory), api_key=ADMIN_KEY)
        keys = {role: admin.create_key(f"{role}-1", role).key for role in ROLES}
        inference_key = admin.create_key("inference-1", "service").key
        trainer_key = admin.create_key("trainer-1", "service").key
        to_memory = httpx.AsyncClient(transport=httpx.ASGITransport(app=memory.app), base_url="http://memory")
        inference_app: FastAPI = create_inference_app(
            InferenceSettings(
                data_dir=root / "inference", auth_keys=True, auth_cache_s=0.0, adapter_poll_s=3600.0
            ),
            policy=load_policy(checkpoint),
            memory_client=AsyncMemoryClient(
                http_client=to_memory, api_key=inference_key, dynamic_headers=relay_headers
            ),
        )
        trainer_memory = MemoryClient(http_client=in_process_client(memory), api_key=trainer_key)
        trainer_app = create_trainer_app(
            TrainerSettings(data_dir=root / "trainer", auth_keys=True, auth_cache_s=0.0, poll_s=3600.0),
            policy=load_policy(checkpoint),
            memory_client=trainer_memory,
            heartbeat_client=trainer_memory,
        )
        clients = {
            "memory": memory,
            "inference": opened.enter_context(TestClient(inference_app)),
            "trainer": opened.enter_context(TestClient(trainer_app)),
        }
        yield {"clients": clients, "keys": keys, "admin": admin, "root": root, "checkpoint": checkpoint}
