"""Security basics of the three real services: with an API key every route but the health checks refuses
a missing or wrong key (walked from the OpenAPI documents, so a new route cannot slip through), the key
never reaches a log line, and adapter uploads take only the adapter's own files."""

from __future__ import annotations

import base64
import logging
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from expres.services.common.auth import PUBLIC_PATHS
from expres.services.inference.config import InferenceSettings
from expres.services.inference.main import create_app as create_inference_app
from expres.services.policy.embedded import load_policy
from expres.services.trainer.config import TrainerSettings
from expres.services.trainer.main import create_app as create_trainer_app
from tests.support.memory import asgi_memory_client, memory_app
from tests.support.policy import adapter_metadata, make_tiny_checkpoint, write_lora_adapter

KEY = "s3cret-key-8f1d2c"


@pytest.fixture(scope="module")
def apps(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, TestClient]]:
    root = tmp_path_factory.mktemp("secure")
    checkpoint = make_tiny_checkpoint(root / "checkpoint")
    memory = memory_app(root / "memory", api_key=KEY)
    built: dict[str, FastAPI] = {
        "memory": memory,
        "inference": create_inference_app(
            InferenceSettings(data_dir=root / "inference", api_key=KEY, adapter_poll_s=3600.0),
            policy=load_policy(checkpoint),
            memory_client=asgi_memory_client(memory),
        ),
        "trainer": create_trainer_app(
            TrainerSettings(data_dir=root / "trainer", api_key=KEY, memory_url="http://127.0.0.1:9"),
            policy=load_policy(checkpoint),
        ),
    }
    clients = {name: TestClient(app) for name, app in built.items()}
    for client in clients.values():
        client.__enter__()
    yield clients
    for client in reversed(list(clients.values())):
        client.__exit__(None, None, None)


def _routes(app: FastAPI) -> list[tuple[str, str]]:
    routes = []
    for path, operations in app.openapi()["paths"].items():
        concrete = re.sub(r"\{[^}]+\}", "x1", path)
        routes += [(method.upper(), concrete) for method in operations]
    return routes


@pytest.mark.parametrize("service", ["memory", "inference", "trainer"])
def test_every_route_but_health_refuses_a_missing_or_wrong_key(
    apps: dict[str, TestClient], service: str
) -> None:
    client = apps[service]
    routes = _routes(client.app)
    assert len(routes) >= 3
    for method, path in routes:
        if path in PUBLIC_PATHS:
            assert client.request(method, path).status_code in (200, 503), path
            continue
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {KEY}"}):
            answer = client.request(method, path, headers=headers, json={})
            assert answer.status_code == 401, f"{method} {path} with {headers}: {answer.status_code}"
            assert answer.headers["www-authenticate"] == "Bearer"
    # and the right key gets past auth (whatever the route then says about an empty body)
    answer = client.request("GET", "/openapi.json", headers={"Authorization": f"Bearer {KEY}"})
    assert answer.status_code == 200


def test_the_key_never_reaches_a_log_line(
    apps: dict[str, TestClient], caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    for client in apps.values():
        for headers in ({"Authorization": f"Bearer {KEY}"}, {"Authorization": f"Bearer {KEY}x"}):
            client.get("/v1/nothing-here", headers=headers)
            client.post("/v1/adaptations", headers=headers, json={"method": "nope"})
    logged = [record for record in caplog.records]
    assert logged  # the requests were logged
    for record in logged:
        assert KEY not in record.getMessage() and KEY not in str(record.__dict__)


def _upload(files: dict[str, bytes], metadata: dict) -> dict:
    return {
        "metadata": metadata,
        "files": {name: base64.b64encode(data).decode() for name, data in files.items()},
    }


def test_adapter_uploads_take_only_the_adapters_own_files(
    apps: dict[str, TestClient], tmp_path: Path
) -> None:
    memory = apps["memory"]
    auth = {"Authorization": f"Bearer {KEY}"}
    policy = load_policy(make_tiny_checkpoint(tmp_path / "checkpoint"))
    directory = write_lora_adapter(policy, tmp_path / "adapter")
    files = {path.name: path.read_bytes() for path in directory.iterdir()}
    metadata = adapter_metadata(policy)
    for name, content, why in (
        ("adapter_model.bin", b"\x80\x04pickle", "not an adapter file"),
        ("../adapter_config.json", b"{}", "plain names"),
        ("notes.txt", b"hi", "not an adapter file"),
    ):
        answer = memory.post("/v1/adapters", headers=auth, json=_upload({**files, name: content}, metadata))
        assert answer.status_code == 422 and why in answer.text, (name, answer.text)
    broken = memory.post(
        "/v1/adapters", headers=auth, json=_upload({**files, "expres_adapter.json": b"[1]"}, metadata)
    )
    assert broken.status_code == 422 and "expres_adapter.json" in broken.text
    huge = {**files, "README.md": b"x" * (memory.app.state.settings.max_adapter_bytes + 1)}
    assert memory.post("/v1/adapters", headers=auth, json=_upload(huge, metadata)).status_code == 413
    stored = memory.post("/v1/adapters", headers=auth, json=_upload(files, metadata))
    assert stored.status_code == 201, stored.text
    assert sorted(f["name"] for f in stored.json()["files"]) == sorted(files)
