"""Retries, error mapping and headers through a scripted httpx transport: what the clients do on the
wire when the service answers 503, drops the connection, or refuses a request."""

from __future__ import annotations

from collections.abc import Callable

import httpx
import pytest

from expres.clients.sdk import (
    AsyncMemoryClient,
    Conflict,
    MemoryClient,
    NotFound,
    RequestTimeout,
    RetryPolicy,
    ServiceUnavailable,
    TransportError,
    Unauthorized,
    ValidationFailed,
)
from tests.support.transport import ScriptedTransport, reply

Script = Callable[..., ScriptedTransport]
STATS = {
    "encoder_id": "enc",
    "embedding_dim": 4,
    "embedding_dtype": "float32",
    "index_kind": "exact",
    "cycle": 2,
    "buffers": {"success": {"count": 1, "capacity": 50}, "failure": {"count": 0, "capacity": 50}},
    "archived": 0,
    "frames": 0,
    "total": 1,
    "bytes_on_disk": 4096,
    "bytes_per_experience": 100.0,
    "raw_bytes_per_experience": 150600.0,
    "compression_ratio": 1506.0,
    "embedding_compression_ratio": 9408.0,
}
EXPERIENCE = {
    "instruction": "put the mug on the plate",
    "instruction_tokens": [1, 2],
    "task": "mug_on_plate",
    "domain": "target",
    "episode_id": "ep-1",
    "step_index": 0,
    "action_chunk": [[0.0] * 7],
    "success": True,
    "embedding": [1.0, 0.0, 0.0, 0.0],
    "encoder_id": "enc",
}
UNAVAILABLE = reply(503, {"detail": "memory store is loading"}, {"Retry-After": "2"})


def client(transport: ScriptedTransport, **options: object) -> MemoryClient:
    return MemoryClient(http_client=transport.sync_client(), **options)  # type: ignore[arg-type]


def test_idempotent_get_is_retried_until_it_succeeds_honouring_retry_after(
    script: Script, sleeps: list[float]
) -> None:
    transport = script(UNAVAILABLE, httpx.ConnectError("refused"), reply(200, STATS))
    stats = client(transport).stats()
    assert stats.cycle == 2 and stats.buffers["success"].count == 1
    assert len(transport.requests) == 3
    assert sleeps[0] >= 2.0  # the server's Retry-After is a floor
    assert len(sleeps) == 2


def test_one_request_id_follows_a_call_across_its_retries(script: Script, sleeps: list[float]) -> None:
    transport = script(UNAVAILABLE, reply(200, STATS))
    client(transport).stats()
    ids = {request.headers["X-Request-ID"] for request in transport.requests}
    assert len(ids) == 1 and ids != {""}


def test_an_insert_is_never_retried(script: Script, sleeps: list[float]) -> None:
    transport = script(UNAVAILABLE, reply(200, {"ids": [1], "archived_ids": [], "cycle": 0}))
    with pytest.raises(ServiceUnavailable) as caught:
        client(transport).insert_experiences([EXPERIENCE])
    assert len(transport.requests) == 1 and sleeps == []
    assert caught.value.retry_after_s == 2.0
    assert "memory store is loading" in str(caught.value)


def test_a_dropped_insert_is_not_resent(script: Script, sleeps: list[float]) -> None:
    transport = script(httpx.ReadError("connection reset"), reply(200, {}))
    with pytest.raises(TransportError, match="POST http://memory.test/v1/experiences failed"):
        client(transport).insert_experiences([EXPERIENCE])
    assert len(transport.requests) == 1


def test_read_only_posts_are_retried(script: Script, sleeps: list[float]) -> None:
    answer = {"results": [{"success": None, "failure": None}], "cycle": 0}
    transport = script(httpx.ReadTimeout("slow"), reply(200, answer))
    result = client(transport).retrieve(queries=[[1.0, 0.0]], encoder_id="enc")
    assert result.cycle == 0 and len(transport.requests) == 2


def test_job_creation_and_claims_are_not_retried_but_heartbeats_are(
    script: Script, sleeps: list[float]
) -> None:
    memory = client(script(UNAVAILABLE))
    with pytest.raises(ServiceUnavailable):
        memory.create_job()
    with pytest.raises(ServiceUnavailable):
        client(script(UNAVAILABLE)).claim_job("worker-1")
    beat = {"state": "running", "stop": False, "lease_expires_at": None}
    transport = script(UNAVAILABLE, reply(200, beat))
    assert client(transport).heartbeat("job-1", "worker-1").stop is False
    assert len(transport.requests) == 2


def test_retries_give_up_after_the_budget_with_the_last_error(script: Script, sleeps: list[float]) -> None:
    transport = script(*[httpx.ConnectTimeout("no route")] * 3)
    with pytest.raises(
        TimeoutError, match=r"GET http://memory.test/v1/stats timed out \(after 3 attempts\)"
    ) as caught:
        client(transport, retry=RetryPolicy(max_retries=2)).stats()
    assert isinstance(caught.value, RequestTimeout)  # the SDK's, also a builtin TimeoutError
    assert len(transport.requests) == 3 and len(sleeps) == 2


def test_a_retry_after_beyond_the_limit_is_raised_not_waited(script: Script, sleeps: list[float]) -> None:
    transport = script(reply(503, {"detail": "down"}, {"Retry-After": "3600"}))
    with pytest.raises(ServiceUnavailable) as caught:
        client(transport).stats()
    assert sleeps == [] and caught.value.retry_after_s == 3600.0


def test_retries_zero_means_one_attempt(script: Script, sleeps: list[float]) -> None:
    transport = script(UNAVAILABLE)
    with pytest.raises(ServiceUnavailable):
        client(transport, retries=0).stats()
    assert len(transport.requests) == 1


def test_error_messages_carry_status_detail_fields_and_request_id(script: Script) -> None:
    body = {
        "detail": "items.0.embedding: expected 4 values",
        "errors": [
            {"field": "items.0.embedding", "message": "expected 4 values", "type": "value_error"},
            {"field": "items.1.task", "message": "Field required", "type": "missing"},
        ],
        "request_id": "req-42",
    }
    with pytest.raises(ValidationFailed) as caught:
        client(script(reply(422, body))).insert_experiences([EXPERIENCE])
    error = caught.value
    assert error.status_code == 422 and error.request_id == "req-42"
    assert error.fields == ["items.0.embedding", "items.1.task"]
    text = str(error)
    assert "422 on POST http://memory.test/v1/experiences" in text
    assert "items.0.embedding: expected 4 values" in text and "items.1.task: Field required" in text
    assert "req-42" in text


@pytest.mark.parametrize(
    ("status", "kind"), [(401, Unauthorized), (404, NotFound), (409, Conflict), (502, ServiceUnavailable)]
)
def test_statuses_map_to_their_exception(
    script: Script, sleeps: list[float], status: int, kind: type
) -> None:
    transport = script(*[reply(status, {"detail": f"said {status}"})] * 4)
    with pytest.raises(kind, match=f"said {status}"):
        client(transport).get_job("job-1")


def test_a_body_that_is_not_the_error_format_still_gives_a_readable_error(script: Script) -> None:
    transport = script(httpx.Response(404, content=b"<html>nginx: no such page</html>"))
    with pytest.raises(NotFound, match="nginx: no such page") as caught:
        client(transport).get_experience(3)
    assert caught.value.request_id is None


def test_the_request_id_header_is_used_when_the_body_has_none(script: Script) -> None:
    transport = script(reply(404, {"detail": "experience 3 not found"}, {"X-Request-ID": "hdr-7"}))
    with pytest.raises(NotFound) as caught:
        client(transport).get_experience(3)
    assert caught.value.request_id == "hdr-7"


def test_api_key_is_sent_as_a_bearer_token(script: Script) -> None:
    transport = script(reply(200, STATS), reply(200, STATS))
    client(transport, api_key="s3cret").stats()
    client(transport).stats()
    assert transport.requests[0].headers["Authorization"] == "Bearer s3cret"
    assert "Authorization" not in transport.requests[1].headers


def test_not_ready_is_an_answer_not_an_error(script: Script, sleeps: list[float]) -> None:
    body = {"ready": False, "service": "memory", "checks": {"index": "rebuilding"}}
    transport = script(reply(503, body))
    answer = client(transport).readyz()
    assert answer.ready is False and answer.checks == {"index": "rebuilding"}
    assert len(transport.requests) == 1


def test_ids_are_escaped_into_one_path_segment(script: Script) -> None:
    transport = script(reply(404, {"detail": "no such job"}))
    with pytest.raises(NotFound):
        client(transport).cancel_job("run/1?x#y")
    assert transport.requests[0].url.raw_path == b"/v1/jobs/run%2F1%3Fx%23y/cancel"


def test_default_timeout_is_not_zero_and_can_be_set(script: Script) -> None:
    transport = script(reply(200, STATS), reply(200, STATS))
    client(transport).stats()
    client(transport, timeout=2.5).stats()
    assert transport.requests[0].extensions["timeout"]["read"] == 10.0
    assert transport.requests[1].extensions["timeout"]["read"] == 2.5


def test_an_owned_client_uses_the_default_memory_url() -> None:
    with MemoryClient() as memory:
        assert memory.base_url == "http://127.0.0.1:8001"


@pytest.mark.anyio
async def test_async_client_retries_idempotent_calls_only(script: Script, sleeps: list[float]) -> None:
    transport = script(UNAVAILABLE, reply(200, STATS), UNAVAILABLE)
    async with AsyncMemoryClient(http_client=transport.async_client(), api_key="k") as memory:
        assert (await memory.stats()).cycle == 2
        with pytest.raises(ServiceUnavailable, match="memory store is loading"):
            await memory.insert_experiences([EXPERIENCE])
    assert len(transport.requests) == 3 and sleeps[0] >= 2.0
    assert all(request.headers["Authorization"] == "Bearer k" for request in transport.requests)


@pytest.mark.anyio
async def test_async_client_maps_transport_failures(script: Script, sleeps: list[float]) -> None:
    transport = script(*[httpx.ConnectError("refused")] * 2)
    memory = AsyncMemoryClient(http_client=transport.async_client(), retries=1)
    with pytest.raises(TransportError, match="ConnectError: refused") as caught:
        await memory.healthz()
    assert not isinstance(caught.value, RequestTimeout) and len(transport.requests) == 2
