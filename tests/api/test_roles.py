"""Keys with roles across the three real services: every route from the OpenAPI documents with a key of
each role against the matrix below; revocation and role changes without a restart; the audit trail
names the operator behind the inference service."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from expres.clients.sdk import MemoryClient
from expres.clients.sdk.testing import in_process_client
from expres.services.common.auth import PUBLIC_PATHS
from expres.services.policy.embedded import load_policy
from tests.support.keyed_stack import ADMIN_KEY, bearer, keyed_stack
from tests.support.memory import memory_app
from tests.support.policy import adapter_metadata, write_lora_adapter

ROBOT, OPERATOR, SERVICE = "robot", "operator", "service"
# Who may call what, besides admin (who may call everything): the deployment's contract.
MATRIX: dict[tuple[str, str, str], set[str]] = {
    ("memory", "POST", "/v1/experiences"): {SERVICE, OPERATOR},
    ("memory", "GET", "/v1/experiences"): {SERVICE, OPERATOR},
    ("memory", "DELETE", "/v1/experiences"): {OPERATOR},
    ("memory", "POST", "/v1/experiences/frames"): {SERVICE, OPERATOR},
    ("memory", "GET", "/v1/experiences/{experience_id}"): {SERVICE, OPERATOR},
    ("memory", "DELETE", "/v1/experiences/{experience_id}"): {OPERATOR},
    ("memory", "POST", "/v1/retrieve"): {SERVICE, OPERATOR},
    ("memory", "POST", "/v1/batches"): {SERVICE, OPERATOR},
    ("memory", "GET", "/v1/cycles"): {SERVICE, OPERATOR},
    ("memory", "POST", "/v1/cycles"): {SERVICE, OPERATOR},
    ("memory", "GET", "/v1/stats"): {SERVICE, OPERATOR},
    ("memory", "POST", "/v1/jobs"): {SERVICE, OPERATOR},
    ("memory", "GET", "/v1/jobs"): {ROBOT, SERVICE, OPERATOR},
    ("memory", "POST", "/v1/jobs/claim"): {SERVICE},
    ("memory", "GET", "/v1/jobs/{job_id}"): {ROBOT, SERVICE, OPERATOR},
    ("memory", "POST", "/v1/jobs/{job_id}/heartbeat"): {SERVICE},
    ("memory", "POST", "/v1/jobs/{job_id}/complete"): {SERVICE},
    ("memory", "POST", "/v1/jobs/{job_id}/fail"): {SERVICE},
    ("memory", "POST", "/v1/jobs/{job_id}/cancel"): {SERVICE, OPERATOR},
    ("memory", "GET", "/v1/adapters"): {ROBOT, SERVICE, OPERATOR},
    ("memory", "POST", "/v1/adapters"): {SERVICE},
    ("memory", "POST", "/v1/adapters/multipart"): {SERVICE},
    ("memory", "GET", "/v1/adapters/active"): {ROBOT, SERVICE, OPERATOR},
    ("memory", "GET", "/v1/adapters/sites"): {ROBOT, SERVICE, OPERATOR},
    ("memory", "POST", "/v1/adapters/deactivate"): {SERVICE, OPERATOR},
    ("memory", "POST", "/v1/adapters/canary/outcomes"): {SERVICE},
    ("memory", "POST", "/v1/adapters/sites/{site}/promote"): {SERVICE, OPERATOR},
    ("memory", "POST", "/v1/adapters/sites/{site}/rollback"): {SERVICE, OPERATOR},
    ("memory", "GET", "/v1/adapters/{adapter_id}"): {ROBOT, SERVICE, OPERATOR},
    ("memory", "DELETE", "/v1/adapters/{adapter_id}"): {OPERATOR},
    ("memory", "GET", "/v1/adapters/{adapter_id}/files/{name}"): {SERVICE, OPERATOR},
    ("memory", "POST", "/v1/adapters/{adapter_id}/activate"): {SERVICE, OPERATOR},
    ("memory", "POST", "/v1/adapters/{adapter_id}/canary"): {SERVICE, OPERATOR},
    ("memory", "POST", "/v1/keys"): set(),
    ("memory", "GET", "/v1/keys"): set(),
    ("memory", "POST", "/v1/keys/{name}/revoke"): set(),
    ("memory", "PATCH", "/v1/keys/{name}"): set(),
    ("memory", "POST", "/v1/keys/introspect"): {SERVICE},
    ("memory", "GET", "/v1/audit"): {OPERATOR},
    ("inference", "POST", "/v1/act"): {ROBOT, OPERATOR},
    ("inference", "GET", "/v1/policy"): {ROBOT, OPERATOR},
    ("inference", "POST", "/act"): {ROBOT, OPERATOR},
    ("inference", "POST", "/v1/episodes/{episode_id}/outcome"): {ROBOT, OPERATOR},
    ("inference", "POST", "/v1/demonstrations"): {ROBOT, OPERATOR},
    ("inference", "POST", "/v1/adaptations"): {OPERATOR},
    ("inference", "GET", "/v1/adaptations"): {ROBOT, OPERATOR},
    ("inference", "GET", "/v1/adaptation-trigger"): {ROBOT, OPERATOR},
    ("inference", "GET", "/v1/adaptations/{job_id}"): {ROBOT, OPERATOR},
    ("inference", "DELETE", "/v1/adaptations/{job_id}"): {OPERATOR},
    ("inference", "GET", "/v1/adapters"): {ROBOT, OPERATOR},
    ("inference", "POST", "/v1/adapters/deactivate"): {OPERATOR},
    ("inference", "POST", "/v1/adapters/{adapter_id}/activate"): {OPERATOR},
    ("inference", "POST", "/v1/adapters/{adapter_id}/canary"): {OPERATOR},
    ("inference", "POST", "/v1/adapters/sites/{site}/promote"): {OPERATOR},
    ("inference", "POST", "/v1/adapters/sites/{site}/rollback"): {OPERATOR},
    ("trainer", "GET", "/v1/worker"): {OPERATOR, SERVICE},
}


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    with keyed_stack(tmp_path_factory.mktemp("roles")) as services:
        yield services


def _operations(app: FastAPI) -> list[tuple[str, str, list[str]]]:
    return [
        (method.upper(), path, spec.get("x-expres-roles", []))
        for path, operations in app.openapi()["paths"].items()
        for method, spec in operations.items()
    ]


@pytest.mark.parametrize("service", ["memory", "inference", "trainer"])
def test_every_route_admits_exactly_the_roles_of_the_matrix(stack: dict[str, Any], service: str) -> None:
    client: TestClient = stack["clients"][service]
    declared = {
        (method, path): roles for method, path, roles in _operations(client.app) if path not in PUBLIC_PATHS
    }
    expected = {(method, path): roles for (name, method, path), roles in MATRIX.items() if name == service}
    assert set(declared) == set(expected), "a route was added or removed: put it in MATRIX"
    for (method, path), roles in sorted(declared.items()):
        assert set(roles) == expected[(method, path)] | {"admin"}, f"{method} {path} declares {roles}"
        concrete = re.sub(r"\{[^}]+\}", "x1", path)
        for role, key in stack["keys"].items():
            answer = client.request(method, concrete, headers=bearer(key), json={})
            allowed = role == "admin" or role in expected[(method, path)]
            assert answer.status_code != 401, f"{role} {method} {path}: {answer.text}"
            assert (answer.status_code == 403) == (not allowed), (
                f"{role} {method} {path}: {answer.status_code}"
            )
            if answer.status_code == 403:
                assert "needs the role" in answer.json()["detail"]


def test_metrics_are_for_operators_and_services(stack: dict[str, Any]) -> None:
    for client in stack["clients"].values():
        assert client.get("/metrics", headers=bearer(stack["keys"]["robot"])).status_code == 403
        assert client.get("/metrics", headers=bearer(stack["keys"]["service"])).status_code == 200


def test_a_revoked_key_and_a_changed_role_take_effect_without_a_restart(stack: dict[str, Any]) -> None:
    admin: MemoryClient = stack["admin"]
    inference: TestClient = stack["clients"]["inference"]
    memory: TestClient = stack["clients"]["memory"]
    key = admin.create_key("robot-temp", "robot").key
    assert inference.get("/v1/adapters", headers=bearer(key)).status_code == 200
    assert inference.post("/v1/adapters/deactivate", headers=bearer(key)).status_code == 403
    assert admin.set_key_role("robot-temp", "operator").role == "operator"
    assert inference.post("/v1/adapters/deactivate", headers=bearer(key)).status_code == 200
    admin.revoke_key("robot-temp")
    assert admin.revoke_key("robot-temp").revoked_at is not None  # again: the same row, no error
    for service in (inference, memory):
        assert service.get("/v1/adapters", headers=bearer(key)).status_code == 401
    assert "robot-temp" not in {k.name for k in admin.list_keys().items}
    assert "robot-temp" in {k.name for k in admin.list_keys(include_revoked=True).items}


def test_keys_are_shown_once_and_names_are_unique_among_active_keys(stack: dict[str, Any]) -> None:
    admin: MemoryClient = stack["admin"]
    created = admin.create_key("arm-3", "robot")
    assert created.key.startswith("expres_") and len(created.key) > 40 and created.prefix == created.key[:12]
    listed = {k.name: k for k in admin.list_keys().items}["arm-3"]
    assert "key" not in listed.model_dump() and listed.created_by == "api-key"
    answer = stack["clients"]["memory"].post(
        "/v1/keys", headers=bearer(ADMIN_KEY), json={"name": "arm-3", "role": "robot"}
    )
    assert answer.status_code == 409
    bad = stack["clients"]["memory"].post(
        "/v1/keys", headers=bearer(ADMIN_KEY), json={"name": "a b", "role": "king"}
    )
    assert bad.status_code == 422 and {e["field"] for e in bad.json()["errors"]} == {"name", "role"}


def test_the_audit_trail_names_the_operator_behind_the_inference_service(
    stack: dict[str, Any], tmp_path: Path
) -> None:
    clients, keys, admin = stack["clients"], stack["keys"], stack["admin"]
    policy = load_policy(stack["checkpoint"])
    service = MemoryClient(http_client=in_process_client(clients["memory"]), api_key=keys["service"])
    adapter = service.upload_adapter(write_lora_adapter(policy, tmp_path / "a"), adapter_metadata(policy))
    activated = clients["inference"].post(
        f"/v1/adapters/{adapter.id}/activate", headers=bearer(keys["operator"])
    )
    assert activated.status_code == 200, activated.text
    refused = clients["memory"].post(f"/v1/adapters/{adapter.id}/activate", headers=bearer(keys["robot"]))
    assert refused.status_code == 403
    trail = admin.audit(path_prefix=f"/v1/adapters/{adapter.id}/activate").items
    assert [(e.actor, e.role, e.via, e.status) for e in trail] == [
        ("robot-1", "robot", None, 403),
        ("operator-1", "operator", "inference-1", 200),
    ]
    assert trail[1].request_id and trail[1].service == "memory"
    uploads = admin.audit(path_prefix="/v1/adapters", actor="service-1", limit=1000).items
    assert ("POST", "/v1/adapters", 201) in {(e.method, e.path, e.status) for e in uploads}
    assert all(e.actor != ADMIN_KEY for e in admin.audit(limit=1000).items)  # names, never keys
    # The operator reads it; a robot may not.
    assert clients["memory"].get("/v1/audit", headers=bearer(keys["operator"])).status_code == 200
    assert clients["memory"].get("/v1/audit", headers=bearer(keys["robot"])).status_code == 403


def test_service_keys_from_the_environment_are_held_and_rotated(tmp_path: Path) -> None:
    first, second = "k" * 40, "j" * 40
    with TestClient(
        memory_app(tmp_path, api_key=ADMIN_KEY, auth_keys=True, service_keys={"inference": first})
    ) as app:
        assert app.get("/v1/stats", headers=bearer(first)).status_code == 200
        assert app.get("/v1/audit", headers=bearer(first)).status_code == 403  # a service key, not more
    # A restart with the same key changes nothing; with a new one, the old one is revoked.
    with TestClient(
        memory_app(tmp_path, api_key=ADMIN_KEY, auth_keys=True, service_keys={"inference": first})
    ) as app:
        admin = MemoryClient(http_client=in_process_client(app), api_key=ADMIN_KEY)
        assert [(k.name, k.role) for k in admin.list_keys(include_revoked=True).items] == [
            ("inference", "service")
        ]
    with TestClient(
        memory_app(tmp_path, api_key=ADMIN_KEY, auth_keys=True, service_keys={"inference": second})
    ) as app:
        assert app.get("/v1/stats", headers=bearer(second)).status_code == 200
        assert app.get("/v1/stats", headers=bearer(first)).status_code == 401
    with pytest.raises(ValueError, match="shorter than 32"):
        memory_app(tmp_path, service_keys={"inference": "short"})
