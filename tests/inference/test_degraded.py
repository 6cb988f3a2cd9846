"""Memory service down: /v1/act serves, writes answer 503 with Retry-After, /readyz says why; plus
auth, health and metrics of the inference app."""

from __future__ import annotations

from expres.clients.sdk import AsyncMemoryClient, RetryPolicy
from tests.support.policy import INSTRUCTION, actions, png_b64, random_frame

DOWN = "http://127.0.0.1:9"  # the discard port: nothing listens, connections are refused at once


def unreachable() -> AsyncMemoryClient:
    return AsyncMemoryClient(DOWN, retry=RetryPolicy(max_retries=0), timeout=1.0)


def test_memory_down_keeps_acting_and_refuses_writes(make_inference):
    client = make_inference(memory_client=unreachable(), memory_retry_after_s=7)
    body = {
        "instruction": INSTRUCTION,
        "image": png_b64(random_frame(0)),
        "episode_id": "ep",
        "step_index": 0,
    }
    served = client.post("/v1/act", json=body)
    assert served.status_code == 200
    # Routing needs the memory: the episode gets the base, said as such, and keeps it.
    assert served.json()["route"] == {**served.json()["route"], "how": "fallback", "site": None}
    assert client.post("/v1/act", json={**body, "step_index": 4}).json()["route"]["how"] == "fallback"
    outcome = {"success": True, "executed_actions": actions(4), "task": "cube"}
    answer = client.post("/v1/episodes/ep/outcome", json=outcome)
    assert answer.status_code == 503 and answer.headers["retry-after"] == "7"
    assert "nothing was stored" in answer.json()["detail"]
    # The episode is kept for the retry (not consumed by the failed write).
    again = client.post("/v1/episodes/ep/outcome", json=outcome)
    assert again.status_code == 503
    demo = {
        "instruction": INSTRUCTION,
        "task": "cube",
        "frames": [png_b64(random_frame(1))],
        "actions": actions(2),
    }
    assert client.post("/v1/demonstrations", json=demo).status_code == 503
    assert client.post("/v1/adaptations", json={}).status_code == 503
    assert client.get("/v1/adapters").status_code == 503
    ready = client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["degraded"] == ["memory"]  # acting still works
    checks = ready.json()["checks"]
    assert checks["policy"] == "ok" and checks["batcher"] == "ok"
    assert checks["memory"].startswith("degraded: unreachable") and "/v1/act serves" in checks["memory"]


def test_ready_health_metrics(inference):
    ready = inference.get("/readyz")
    assert ready.status_code == 200, ready.text
    assert ready.json()["checks"] == {"policy": "ok", "batcher": "ok", "memory": "ok"}
    assert ready.json()["degraded"] == []
    assert inference.get("/healthz").json()["service"] == "inference"
    inference.post("/v1/act", json={"instruction": INSTRUCTION, "image": png_b64(random_frame(0))})
    metrics = inference.get("/metrics").text
    assert "expres_inference_batched_requests 1.0" in metrics and 'route="/v1/act"' in metrics


def test_api_key_is_required_except_on_health(make_inference):
    client = make_inference(api_key="s3cret")
    body = {"instruction": INSTRUCTION, "image": png_b64(random_frame(0))}
    assert client.post("/v1/act", json=body).status_code == 401
    assert client.post("/v1/act", json=body, headers={"Authorization": "Bearer s3cret"}).status_code == 200
    assert client.get("/healthz").status_code == 200
    assert client.post("/act", content=b"{}").status_code == 401
