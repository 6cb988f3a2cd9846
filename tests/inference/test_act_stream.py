"""`WS /v1/act/stream`: the same queries and answers as `POST /v1/act` on one websocket. Every refused
query is answered with the status and the field the route would name, and the stream stays open;
the handshake is authenticated as a route is."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from starlette.testclient import WebSocketDenialResponse
from starlette.websockets import WebSocketDisconnect

from expres.clients.sdk.act_stream import encode_query
from expres.schemas.act_stream import ACT_STREAM_PATH, pack_query
from expres.schemas.auth import KeyUpdate
from expres.services.inference.images import encode_png
from tests.support.keyed_stack import bearer, keyed_stack
from tests.support.policy import INSTRUCTION, actions, png_b64, random_frame

KEY = "stream-test-key-000000000000000000"
AppFactory = Callable[..., TestClient]  # the `make_inference` fixture


def _reply(ws: Any, message: bytes | str) -> dict[str, Any]:
    if isinstance(message, bytes):
        ws.send_bytes(message)
    else:
        ws.send_text(message)
    reply: dict[str, Any] = json.loads(ws.receive_text())
    return reply


def _refused(reply: dict[str, Any], status: int, field: str | None = None) -> str:
    assert reply["status"] == status and reply.get("response") is None, reply
    error = reply["error"]
    assert error["request_id"]
    if field is not None:
        assert [e["field"] for e in error["errors"]] == [field], error
    return str(error["detail"])


def test_a_stream_query_answers_as_post_v1_act_and_records_the_episode(inference: TestClient) -> None:
    frame = random_frame(3)
    posted = inference.post(
        "/v1/act", json={"instruction": INSTRUCTION, "image": png_b64(frame), "site": "kitchen"}
    ).json()
    with inference.websocket_connect(ACT_STREAM_PATH) as ws:
        raw = _reply(ws, encode_query(INSTRUCTION, frame, site="kitchen"))
        png = _reply(ws, encode_query(INSTRUCTION, encode_png(frame), site="kitchen"))
        text = _reply(
            ws, json.dumps({"instruction": INSTRUCTION, "image": png_b64(frame), "site": "kitchen"})
        )
        for reply in (raw, png, text):
            assert reply["status"] == 200 and reply.get("error") is None
            answer = reply["response"]
            assert answer["actions"] == posted["actions"] and answer["route"] == posted["route"]
            assert answer["timing"]["infer_ms"] > 0 and answer["batch_size"] == 1
        # An episode queried over the stream keeps its frames for the outcome, as over HTTP.
        for step in (0, 4):
            query = encode_query(INSTRUCTION, random_frame(step), episode_id="ws-ep", step_index=step)
            assert _reply(ws, query)["response"]["step_index"] == step
    outcome = inference.post(
        "/v1/episodes/ws-ep/outcome",
        json={"success": True, "executed_actions": actions(8), "task": "cube", "domain": "kitchen"},
    )
    assert outcome.status_code == 201, outcome.text
    assert len(outcome.json()["experience_ids"]) == 2


@pytest.mark.parametrize(
    ("message", "field", "words"),
    [
        (b"ab", "message", "4-byte header length"),
        (b"\x00\x00\x10\x00{}", "message", "runs past"),
        (pack_query(b"{not json", b"\x89PNG"), "header", "not a JSON object"),
        (pack_query(b'{"instruction": ""}', b"x" * 10), "instruction", "at least 1 character"),
        (pack_query(b'{"instruction": "go", "colour": 1}', b"x"), "colour", "Extra inputs"),
        (pack_query(b'{"instruction": "go"}', b""), "image", "no frame bytes"),
        (pack_query(b'{"instruction": "go"}', b"not a picture"), "image", "not a PNG or JPEG"),
        (
            pack_query(b'{"instruction": "go", "image": {"format": "raw", "shape": [48, 48, 3]}}', b"x" * 9),
            "image",
            "needs 6912 bytes, got 9",
        ),
        (pack_query(b'{"instruction": "go", "image": {"format": "raw"}}', b"x"), "image", "needs its shape"),
        (
            pack_query(b'{"instruction": "go", "episode_id": "e1"}', encode_png(random_frame(0))),
            "body",
            "step_index: required",
        ),
        ("{", "body", "not a JSON object"),
        ('{"instruction": "go"}', "image", "Field required"),
    ],
)
def test_a_bad_query_is_a_422_naming_its_field_and_the_stream_goes_on(
    inference: TestClient, message: bytes | str, field: str, words: str
) -> None:
    with inference.websocket_connect(ACT_STREAM_PATH) as ws:
        detail = _refused(_reply(ws, message), 422, field)
        assert words in detail, detail
        assert _reply(ws, encode_query(INSTRUCTION, random_frame(1)))["status"] == 200


def test_a_message_over_the_size_limit_is_a_413(make_inference: AppFactory) -> None:
    client = make_inference(max_request_bytes=4096)
    with client.websocket_connect(ACT_STREAM_PATH) as ws:
        detail = _refused(_reply(ws, encode_query(INSTRUCTION, random_frame(1))), 413)
        assert "over the limit of 4096 bytes" in detail
        small = encode_query(INSTRUCTION, encode_png(random_frame(1, size=8)))
        assert len(small) < 4096 and _reply(ws, small)["status"] == 200


def test_the_handshake_needs_the_key_and_each_query_draws_on_the_act_budget(
    make_inference: AppFactory,
) -> None:
    client = make_inference(api_key=KEY, rate_limits={"admin.act": "0.01/s burst 2"})
    for headers, why in (({}, "missing bearer token"), (bearer("wrong"), "invalid or revoked")):
        with (
            pytest.raises(WebSocketDenialResponse) as denied,
            client.websocket_connect(ACT_STREAM_PATH, headers=headers),
        ):
            pass
        assert denied.value.status_code == 401 and why in denied.value.json()["detail"]
    with client.websocket_connect(ACT_STREAM_PATH, headers=bearer(KEY)) as ws:
        query = encode_query(INSTRUCTION, random_frame(1))
        assert [_reply(ws, query)["status"] for _ in range(2)] == [200, 200]
        limited = _reply(ws, query)
        assert "rate limit" in _refused(limited, 429) and limited["retry_after_s"] >= 1
    metrics = client.get("/metrics", headers=bearer(KEY)).text
    assert 'method="WS",route="/v1/act/stream",service="inference",status="200"} 2.0' in metrics
    assert 'method="WS",route="/v1/act/stream",service="inference",status="429"} 1.0' in metrics


def test_roles_and_site_bound_keys_hold_on_the_stream(tmp_path: Path) -> None:
    with keyed_stack(tmp_path) as stack:
        inference: TestClient = stack["clients"]["inference"]
        arm = stack["admin"].create_key("arm-kitchen", "robot", site="kitchen").key
        service_key = bearer(stack["keys"]["service"])
        with (
            pytest.raises(WebSocketDenialResponse) as denied,
            inference.websocket_connect(ACT_STREAM_PATH, headers=service_key),
        ):
            pass
        assert denied.value.status_code == 403 and "needs the role robot or operator" in denied.value.text
        with inference.websocket_connect(ACT_STREAM_PATH, headers=bearer(arm)) as ws:
            served = _reply(ws, encode_query(INSTRUCTION, random_frame(1)))
            assert served["response"]["route"] == {**served["response"]["route"], "site": "kitchen"}
            detail = _refused(_reply(ws, encode_query(INSTRUCTION, random_frame(1), site="lab")), 403, "site")
            assert "bound to site 'kitchen'" in detail


def test_an_open_stream_sees_its_key_revoked_or_rebound(tmp_path: Path) -> None:
    with keyed_stack(tmp_path) as stack:
        inference: TestClient = stack["clients"]["inference"]
        admin = stack["admin"]
        arm = admin.create_key("arm-2", "robot").key
        with inference.websocket_connect(ACT_STREAM_PATH, headers=bearer(arm)) as ws:
            lab = encode_query(INSTRUCTION, random_frame(1), site="lab")
            assert _reply(ws, lab)["response"]["route"]["site"] == "lab"
            admin.update_key("arm-2", KeyUpdate(site="kitchen"))  # bound while the stream is open
            assert "bound to site 'kitchen'" in _refused(_reply(ws, lab), 403, "site")
            admin.revoke_key("arm-2")
            assert "invalid or revoked" in _refused(_reply(ws, lab), 401)
            with pytest.raises(WebSocketDisconnect) as closed:
                ws.receive_text()
            assert closed.value.code == 1008
