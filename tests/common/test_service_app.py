"""The shared plumbing through a throwaway app: auth, error format, request ids, metrics, body limit."""

from __future__ import annotations

import json
import logging

import pytest
from fastapi.testclient import TestClient
from pydantic import BaseModel, Field

from expres.services.common.app import create_service_app
from expres.services.common.auth import admits
from expres.services.common.exceptions import (
    ConflictError,
    InvalidInputError,
    NotFoundError,
    UnavailableError,
)
from expres.services.common.logs import JsonFormatter
from expres.services.common.routing import api_router
from expres.services.common.settings import ServiceSettings


class Item(BaseModel):
    name: str
    values: list[float] = Field(min_length=2)


router = api_router()  # the routers of every service are made this way


@router.post("/v1/items")
@admits("robot")
async def add_item(item: Item) -> dict[str, int]:
    return {"count": len(item.values)}


@router.post("/v1/upload")
@admits("robot")
async def upload(item: Item) -> dict[str, int]:
    return {"count": len(item.values)}


@router.get("/v1/fail/{kind}")
@admits("robot")
async def fail(kind: str) -> None:
    errors = {
        "missing": NotFoundError("item 7 not found"),
        "conflict": ConflictError("encoder mismatch"),
        "invalid": InvalidInputError("items.0.embedding", "expected 1024 values, got 3"),
        "down": UnavailableError("memory service unreachable", retry_after_s=7),
    }
    if kind in errors:
        raise errors[kind]
    raise RuntimeError("boom with internals")


def make_client(api_key: str | None = None, max_bytes: int = 2048) -> TestClient:
    settings = ServiceSettings(api_key=api_key, max_request_bytes=max_bytes)
    app = create_service_app(
        service="demo",
        version="0.0.1",
        settings=settings,
        routers=[router],
        readiness=lambda _: {"index": "ok", "database": "ok"},
        body_limit_overrides={"/v1/upload": 100_000},
    )
    return TestClient(app)


def test_validation_error_names_the_field():
    response = make_client().post("/v1/items", json={"name": "a", "values": [1.0]})
    assert response.status_code == 422
    body = response.json()
    assert "values" in body["detail"]
    assert body["errors"][0]["field"] == "values"
    assert body["request_id"] == response.headers["x-request-id"]


@pytest.mark.parametrize(
    "body",
    [b'{"name": "a", "values": [1.0, 2.0', b"not json at all", b'{"name": "a", "values": [1, 2]} trailing'],
)
def test_malformed_json_is_a_422_like_fastapi_answers(body):
    response = make_client().post("/v1/items", content=body, headers={"content-type": "application/json"})
    assert response.status_code == 422
    assert response.json()["errors"][0]["type"] == "json_invalid"


def test_json_bodies_keep_the_standard_semantics():
    client = make_client()
    payload = '{"name": "caf\\u00e9 \\ud83e\\udd16", "values": [1e-3, -2, 1.5e300], "name": "b"}'
    response = client.post("/v1/items", content=payload, headers={"content-type": "application/json"})
    assert response.status_code == 200 and response.json() == {"count": 3}  # duplicate key: last wins
    assert client.post("/v1/items", json=[1, 2]).status_code == 422  # not an object


def test_service_errors_map_to_status_codes():
    client = make_client()
    assert client.get("/v1/fail/missing").status_code == 404
    conflict = client.get("/v1/fail/conflict")
    assert conflict.status_code == 409
    assert conflict.json() == {"detail": "encoder mismatch", "request_id": conflict.headers["x-request-id"]}
    invalid = client.get("/v1/fail/invalid")
    assert invalid.status_code == 422
    assert invalid.json()["errors"][0]["field"] == "items.0.embedding"
    down = client.get("/v1/fail/down")
    assert down.status_code == 503 and down.headers["retry-after"] == "7"
    assert client.get("/v1/nowhere").json()["detail"] == "Not Found"


def test_unexpected_error_is_a_500_without_internals():
    response = make_client().get("/v1/fail/crash")
    assert response.status_code == 500
    assert "boom" not in response.text
    assert response.json()["request_id"] == response.headers["x-request-id"]


def test_auth_required_except_health():
    client = make_client(api_key="s3cret")
    assert client.get("/healthz").status_code == 200
    assert client.get("/readyz").status_code == 200
    assert client.post("/v1/items", json={"name": "a", "values": [1, 2]}).status_code == 401
    assert client.get("/metrics").status_code == 401
    wrong = client.post(
        "/v1/items", json={"name": "a", "values": [1, 2]}, headers={"Authorization": "Bearer x"}
    )
    assert wrong.status_code == 401
    ok = client.post(
        "/v1/items", json={"name": "a", "values": [1, 2]}, headers={"Authorization": "Bearer s3cret"}
    )
    assert ok.status_code == 200 and ok.json() == {"count": 2}


def test_request_id_is_echoed_or_generated():
    client = make_client()
    assert (
        client.get("/healthz", headers={"X-Request-ID": "robot-7.step-3"}).headers["x-request-id"]
        == "robot-7.step-3"
    )
    generated = client.get("/healthz", headers={"X-Request-ID": "bad id with spaces"}).headers["x-request-id"]
    assert generated != "bad id with spaces" and len(generated) == 32


def test_body_limit_by_declared_length_and_by_stream():
    client = make_client(max_bytes=2048)
    big = {"name": "a", "values": [0.5] * 1000}
    assert client.post("/v1/items", json=big).status_code == 413

    def chunks():  # no Content-Length: the middleware must count what streams in
        payload = json.dumps(big).encode()
        for start in range(0, len(payload), 512):
            yield payload[start : start + 512]

    streamed = client.post("/v1/items", content=chunks(), headers={"content-type": "application/json"})
    assert streamed.status_code == 413
    assert "2048" in streamed.json()["detail"]
    # A route with its own, larger limit accepts the same body.
    assert client.post("/v1/upload", json=big).status_code == 200


def test_metrics_count_requests_by_route_template():
    client = make_client()
    client.get("/v1/fail/missing")
    client.get("/v1/fail/conflict")
    text = client.get("/metrics").text
    assert 'route="/v1/fail/{kind}"' in text
    assert (
        'expres_http_requests_total{method="GET",route="/v1/fail/{kind}",service="demo",status="404"} 1.0'
        in text
    )


def test_readiness_reports_checks():
    settings = ServiceSettings()
    app = create_service_app(
        service="demo", version="0", settings=settings, readiness=lambda _: {"index": "loading"}
    )
    response = TestClient(app).get("/readyz")
    assert response.status_code == 503
    assert response.json() == {
        "ready": False,
        "service": "demo",
        "degraded": [],
        "checks": {"index": "loading"},
    }
    degraded = create_service_app(
        service="demo",
        version="0",
        settings=settings,
        readiness=lambda _: {"index": "ok", "upstream": "degraded: unreachable"},
    )
    response = TestClient(degraded).get("/readyz")
    assert response.status_code == 200 and response.json()["degraded"] == ["upstream"]


def test_settings_read_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("EXPRES_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("EXPRES_API_KEY", "")
    monkeypatch.setenv("EXPRES_MAX_REQUEST_BYTES", "4096")
    settings = ServiceSettings()
    assert settings.data_dir == tmp_path
    assert settings.api_key_value() is None
    assert settings.max_request_bytes == 4096
    monkeypatch.setenv("EXPRES_LOG_LEVEL", "LOUD")
    with pytest.raises(ValueError, match="log_level"):
        ServiceSettings()


def test_json_log_line_carries_extras():
    record = logging.LogRecord("x", logging.INFO, __file__, 1, "hello %s", ("you",), None)
    record.status = 201
    line = json.loads(JsonFormatter("demo").format(record))
    assert line["message"] == "hello you" and line["status"] == 201 and line["service"] == "demo"


def test_log_lines_are_written_by_the_listener_with_request_id_and_traceback():
    import io

    from expres.services.common.logs import configure_logging, reset_request_id, set_request_id, stop_logging

    stream = io.StringIO()
    configure_logging("demo", "INFO", stream=stream)
    try:
        token = set_request_id("req-42")
        try:
            logging.getLogger("expres.test").info("hello %s", "you", extra={"status": 201})
            try:
                raise RuntimeError("boom")
            except RuntimeError:
                logging.getLogger("expres.test").exception("failed")
        finally:
            reset_request_id(token)
        logging.getLogger("expres.test").debug("below the level")
        logging.getLogger("expres.test").info("outside a request")
    finally:
        stop_logging()  # flushes the queue; the lines are formatted on the listener thread
        logging.getLogger().handlers = []
    lines = [json.loads(line) for line in stream.getvalue().splitlines()]
    assert [line["message"] for line in lines] == ["hello you", "failed", "outside a request"]
    assert all(line["request_id"] == "req-42" and line["service"] == "demo" for line in lines[:2])
    assert "request_id" not in lines[2]
    assert lines[0]["status"] == 201 and "exception" not in lines[0]
    assert "RuntimeError: boom" in lines[1]["exception"]
