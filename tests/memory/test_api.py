"""Every memory endpoint through TestClient, with its errors."""

from __future__ import annotations

import base64

import pytest
from fastapi.testclient import TestClient

from expres.services.memory.config import MemorySettings
from expres.services.memory.main import create_app
from tests.support.memory import DIM, ENCODER, basis, experience_payload, peft_files


@pytest.fixture
def client(tmp_path):
    settings = MemorySettings(
        data_dir=tmp_path,
        embedding_dim=DIM,
        success_capacity=10,
        failure_capacity=10,
        max_request_bytes=200_000,
        max_experience_bytes=200_000,
    )
    with TestClient(create_app(settings)) as test_client:
        yield test_client


def insert(client, *payloads):
    response = client.post("/v1/experiences", json={"items": list(payloads)})
    assert response.status_code == 201, response.text
    return response.json()["ids"]


def test_insert_get_list_delete(client):
    ids = insert(
        client, experience_payload(basis(0)), experience_payload(basis(1), success=False, episode_id="e2")
    )
    record = client.get(f"/v1/experiences/{ids[0]}").json()
    assert record["placement"] == "success" and record["embedding"][0] == 1.0
    assert record["action_chunk"][0] == pytest.approx([0.1, 0.0, -0.1, 0.0, 0.0, 0.2, 1.0])
    listed = client.get("/v1/experiences", params={"success": "false"}).json()
    assert [i["id"] for i in listed["items"]] == [ids[1]] and listed["total"] == 1
    assert client.delete(f"/v1/experiences/{ids[0]}").json() == {"deleted": 1}
    assert client.get(f"/v1/experiences/{ids[0]}").status_code == 404
    assert client.delete("/v1/experiences", params={"episode_id": "e2"}).json() == {"deleted": 1}
    assert client.delete("/v1/experiences").status_code == 422


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ({"embedding": [1.0, 2.0]}, "items.0.embedding"),
        ({"embedding": [0.0] * DIM}, "items.0.embedding"),
        ({"action_chunk": [[0.0] * 6]}, "items.0.action_chunk"),
        ({"action_chunk": []}, "items.0.action_chunk"),
        ({"success": None}, "items.0.success"),
        ({"success": "yes"}, "items.0.success"),  # a label is a JSON boolean, never coerced
        ({"success": 1}, "items.0.success"),
        ({"source": "robot"}, "items.0.source"),
        ({"instruction_tokens": [-1]}, "items.0.instruction_tokens"),
        ({"step_index": -2}, "items.0.step_index"),
        ({"unknown_field": 1}, "items.0.unknown_field"),
    ],
)
def test_bad_experiences_are_422_naming_the_field(client, override, field):
    response = client.post("/v1/experiences", json={"items": [{**experience_payload(basis(0)), **override}]})
    assert response.status_code == 422
    assert response.json()["errors"][0]["field"] == field
    assert field in response.json()["detail"]


def test_missing_field_and_other_encoder(client):
    payload = experience_payload(basis(0))
    del payload["task"]
    assert (
        client.post("/v1/experiences", json={"items": [payload]}).json()["errors"][0]["field"]
        == "items.0.task"
    )
    insert(client, experience_payload(basis(0)))
    conflict = client.post("/v1/experiences", json={"items": [experience_payload(basis(0), encoder_id="x")]})
    assert conflict.status_code == 409 and "encoder" in conflict.json()["detail"]


def test_oversized_body_is_413(client):
    items = [experience_payload(basis(0)) for _ in range(1500)]
    assert client.post("/v1/experiences", json={"items": items}).status_code == 413


def test_retrieve_batches_cycles_stats(client):
    ids = insert(client, *[experience_payload(basis(i % DIM), success=i % 2 == 0) for i in range(12)])
    retrieved = client.post(
        "/v1/retrieve", json={"queries": [basis(0)], "encoder_id": ENCODER, "k": 2}
    ).json()
    assert retrieved["results"][0]["success"]["hits"][0]["similarity"] == pytest.approx(1.0)
    assert (
        client.post("/v1/retrieve", json={"queries": [basis(0)], "encoder_id": ENCODER, "k": 0}).status_code
        == 422
    )
    batches = client.post(
        "/v1/batches", json={"encoder_id": ENCODER, "anchor_ids": ids[:1], "seed": 1, "k": 5}
    ).json()
    assert len(batches["batches"][0]["successes"]) == 3 and len(batches["batches"][0]["failures"]) == 2
    assert client.post("/v1/batches", json={"encoder_id": ENCODER, "anchor_ids": [12345]}).status_code == 404
    assert client.get("/v1/cycles").json() == {"cycle": 0}
    assert client.post("/v1/cycles").json() == {"cycle": 1}
    assert client.post("/v1/cycles", json={"expected_cycle": 0}).status_code == 409
    stats = client.get("/v1/stats").json()
    assert stats["buffers"]["success"] == {"count": 6, "capacity": 10} and stats["cycle"] == 1


def test_job_endpoints(client):
    job = client.post("/v1/jobs", json={"spec": {"method": "no_replay", "overrides": {"lr": 1e-4}}}).json()
    assert job["state"] == "queued"
    assert (
        client.post("/v1/jobs", json={"spec": {"method": "magic"}}).json()["errors"][0]["field"]
        == "spec.method"
    )
    claimed = client.post("/v1/jobs/claim", json={"worker_id": "w1", "lease_s": 30}).json()["job"]
    assert claimed["id"] == job["id"] and claimed["state"] == "running"
    assert client.post("/v1/jobs/claim", json={"worker_id": "w2"}).json() == {"job": None}
    beat = client.post(
        f"/v1/jobs/{job['id']}/heartbeat", json={"worker_id": "w1", "progress": {"step": 1, "total": 4}}
    ).json()
    assert beat["stop"] is False
    assert client.post(f"/v1/jobs/{job['id']}/heartbeat", json={"worker_id": "w2"}).status_code == 409
    done = client.post(
        f"/v1/jobs/{job['id']}/complete", json={"worker_id": "w1", "result": {"adapter_id": "a"}}
    )
    assert done.json()["state"] == "succeeded"
    assert client.get(f"/v1/jobs/{job['id']}").json()["progress"] == {"step": 4, "total": 4, "message": None}
    assert client.get("/v1/jobs", params={"state": "succeeded"}).json()["total"] == 1
    assert client.get("/v1/jobs/unknown").status_code == 404
    other = client.post("/v1/jobs", json={}).json()
    assert client.post(f"/v1/jobs/{other['id']}/cancel").json()["state"] == "cancelled"
    failing = client.post("/v1/jobs", json={}).json()
    client.post("/v1/jobs/claim", json={"worker_id": "w1"})
    failed = client.post(
        f"/v1/jobs/{failing['id']}/fail", json={"worker_id": "w1", "error": "diverged"}
    ).json()
    assert failed["state"] == "failed" and failed["error"] == "diverged"


def test_adapter_endpoints_json_and_multipart(client):
    files = peft_files()
    metadata = {"job_id": "j", "base_checkpoint_id": "base", "encoder_id": ENCODER, "metrics": {"gate": 0.1}}
    body = {"metadata": metadata, "files": {n: base64.b64encode(c).decode() for n, c in files.items()}}
    created = client.post("/v1/adapters", json=body)
    assert created.status_code == 201, created.text
    adapter_id = created.json()["id"]
    bad = client.post("/v1/adapters", json={**body, "files": {**body["files"], "adapter_config.json": "%%%"}})
    assert bad.status_code == 422 and bad.json()["errors"][0]["field"] == "files.adapter_config.json"
    multipart = client.post(
        "/v1/adapters/multipart",
        data={"metadata": '{"base_checkpoint_id": "base", "encoder_id": "e"}'},
        files=[("files", (name, content)) for name, content in files.items()],
    )
    assert multipart.status_code == 201, multipart.text
    missing = client.post(
        "/v1/adapters/multipart",
        data={"metadata": '{"encoder_id": "e"}'},
        files=[("files", (n, c)) for n, c in files.items()],
    )
    assert (
        missing.status_code == 422 and missing.json()["errors"][0]["field"] == "metadata.base_checkpoint_id"
    )
    assert len(client.get("/v1/adapters").json()) == 2
    download = client.get(f"/v1/adapters/{adapter_id}/files/adapter_model.safetensors")
    assert download.content == files["adapter_model.safetensors"]
    assert client.get("/v1/adapters/active").json()["adapter"] is None
    assert client.post(f"/v1/adapters/{adapter_id}/activate").json()["adapter"]["id"] == adapter_id
    assert client.get(f"/v1/adapters/{adapter_id}").json()["active"] is True
    assert client.delete(f"/v1/adapters/{adapter_id}").status_code == 409
    assert client.post("/v1/adapters/deactivate").json()["adapter"] is None
    assert client.delete(f"/v1/adapters/{adapter_id}").status_code == 204
    assert client.get(f"/v1/adapters/{adapter_id}").status_code == 404


def test_health_metrics_openapi_and_auth(tmp_path):
    settings = MemorySettings(data_dir=tmp_path, embedding_dim=DIM, api_key="k")
    with TestClient(create_app(settings)) as client:
        assert client.get("/readyz").json()["ready"] is True
        assert client.get("/v1/stats").status_code == 401
        headers = {"Authorization": "Bearer k"}
        stats = client.get("/v1/stats", headers=headers).json()
        assert stats["embedding_compression_ratio"] == pytest.approx(224 * 224 * 3 / (DIM * 4))
        assert "expres_memory_buffer_experiences" in client.get("/metrics", headers=headers).text
        paths = client.get("/openapi.json").json()["paths"]
        assert {"/v1/experiences", "/v1/retrieve", "/v1/batches", "/v1/jobs/claim", "/v1/adapters"} <= set(
            paths
        )


def test_default_dimension_compression_is_the_papers():
    from expres.schemas.memory import RAW_IMAGE_BYTES

    assert RAW_IMAGE_BYTES / (MemorySettings().embedding_dim * 4) == pytest.approx(36.75)


@pytest.mark.parametrize(
    ("method", "path", "body", "field"),
    [
        ("post", "/v1/batches", {"encoder_id": ENCODER, "anchor_ids": [2**64]}, "anchor_ids.0"),
        ("post", "/v1/batches", {"encoder_id": ENCODER, "anchor_ids": [1], "seed": 2**64}, "seed"),
        (
            "post",
            "/v1/batches",
            {"encoder_id": ENCODER, "anchor_ids": [1], "replay_cycle": 2**40},
            "replay_cycle",
        ),
        (
            "post",
            "/v1/retrieve",
            {"encoder_id": ENCODER, "queries": [basis(0)], "filters": {"exclude_ids": [2**64]}},
            "filters.exclude_ids.0",
        ),
        ("get", "/v1/experiences?cycle=18446744073709551616", None, "cycle"),
        ("get", "/v1/experiences?min_cycle=18446744073709551616", None, "min_cycle"),
        ("get", "/v1/experiences?cursor=18446744073709551616", None, "cursor"),
        ("get", "/v1/experiences/18446744073709551616", None, "experience_id"),
        ("delete", "/v1/experiences/18446744073709551616", None, "experience_id"),
        ("post", "/v1/cycles", {"expected_cycle": 2**64}, "expected_cycle"),
    ],
)
def test_integers_beyond_storage_are_422_naming_the_field(client, method, path, body, field):
    """An id, cycle, seed or cursor beyond 64 bits (cycles: 31) cannot reach SQLite or the index."""
    response = client.request(method.upper(), path, json=body)
    assert response.status_code == 422, response.text
    assert field in response.json()["detail"]


@pytest.mark.parametrize("cursor", ["²", "١٢", "-1", "1.5", " 7", str(2**63)])
def test_a_cursor_that_is_not_a_plain_decimal_is_a_422(client, cursor):
    # "²".isdigit() is True and int("²") raises (found by the long fuzz run as a 500); 2**63 overflowed
    # SQLite's OFFSET in the job listing
    for path in ("/v1/experiences", "/v1/jobs"):
        answer = client.get(path, params={"cursor": cursor})
        assert answer.status_code == 422, (path, cursor, answer.text)
        assert answer.json()["errors"][0]["field"] == "cursor"


def test_a_job_belongs_to_the_one_site_of_its_anchors_or_is_refused_naming_them(client):
    insert(client, experience_payload(basis(0), episode_id="k-1", domain="kitchen"))
    insert(client, experience_payload(basis(1), episode_id="l-1", domain="lab"))
    one = client.post("/v1/jobs", json={"spec": {"episode_ids": ["k-1"]}})
    assert one.status_code == 201 and one.json()["spec"]["site"] == "kitchen"
    both = client.post("/v1/jobs", json={"spec": {"episode_ids": ["k-1", "l-1"]}})
    assert both.status_code == 422
    assert both.json()["errors"][0]["field"] == "spec.site" and "kitchen, lab" in both.json()["detail"]
    cycle = client.post("/v1/jobs", json={"spec": {}})  # the current cycle's data: both sites
    assert cycle.status_code == 422
    named = client.post("/v1/jobs", json={"spec": {"episode_ids": ["k-1", "l-1"], "site": "lab"}})
    assert named.status_code == 201 and named.json()["spec"]["site"] == "lab"
