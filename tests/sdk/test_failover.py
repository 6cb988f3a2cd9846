"""Several base URLs (replicas of one service): which calls move to the next replica, when, and which
never do. The transport is scripted (it records every request's host), the client is the real one."""

from __future__ import annotations

import httpx
import pytest

from expres.clients.sdk import AsyncMemoryClient, MemoryClient, ServiceUnavailable, TransportError
from expres.clients.sdk.errors import REQUEST_ID_HEADER
from expres.clients.sdk.transport import base_urls_of
from tests.support.memory import experience
from tests.support.transport import reply

A, B = "http://replica-a:8001", "http://replica-b:8001"
HEALTH = {"status": "ok", "service": "memory", "version": "0.1.0"}
INSERTED = {"ids": [1], "archived_ids": [], "cycle": 0}


def refused(host: str) -> httpx.ConnectError:
    return httpx.ConnectError(f"connection refused by {host}")


def hosts(transport) -> list[str]:
    return [request.url.host for request in transport.requests]


def test_an_idempotent_call_moves_to_the_next_replica_at_once_and_stays_there(script, sleeps):
    transport = script(refused("a"), reply(200, HEALTH), reply(200, HEALTH))
    memory = MemoryClient([A, B], http_client=transport.sync_client())
    assert memory.healthz().service == "memory"
    assert hosts(transport) == ["replica-a", "replica-b"]
    assert sleeps == []  # the first round through the replicas does not wait
    assert memory.base_url == B  # the replica that answered is tried first next time
    memory.healthz()
    assert hosts(transport)[-1] == "replica-b"
    # One call, one request id, whichever replica served it.
    first, second = transport.requests[:2]
    assert first.headers[REQUEST_ID_HEADER] == second.headers[REQUEST_ID_HEADER]


def test_a_503_moves_an_idempotent_call_on(script, sleeps):
    transport = script(reply(503, {"detail": "busy"}, {"Retry-After": "5"}), reply(200, HEALTH))
    memory = MemoryClient(f"{A}, {B}", http_client=transport.sync_client())  # a setting's string
    memory.healthz()
    assert hosts(transport) == ["replica-a", "replica-b"] and sleeps == []


def test_a_write_moves_on_only_when_its_connection_was_refused(script, sleeps):
    transport = script(refused("a"), reply(201, INSERTED))
    memory = MemoryClient([A, B], http_client=transport.sync_client())
    assert memory.insert_experiences([experience([1.0, 0, 0, 0])]).ids == [1]
    assert hosts(transport) == ["replica-a", "replica-b"]

    # Sent, then the answer was lost: replica A may have stored it, so nothing is sent again.
    lost = script(httpx.ReadTimeout("no answer"), reply(201, INSERTED))
    memory = MemoryClient([A, B], http_client=lost.sync_client())
    with pytest.raises(TransportError):
        memory.insert_experiences([experience([1.0, 0, 0, 0])])
    assert hosts(lost) == ["replica-a"]

    # A 503 answer to a write is the caller's to retry (it knows whether the write is idempotent).
    busy = script(reply(503, {"detail": "busy"}, {"Retry-After": "1"}), reply(201, INSERTED))
    memory = MemoryClient([A, B], http_client=busy.sync_client())
    with pytest.raises(ServiceUnavailable):
        memory.insert_experiences([experience([1.0, 0, 0, 0])])
    assert hosts(busy) == ["replica-a"]


def test_with_every_replica_down_the_retries_cycle_through_them_with_backoff(script, sleeps):
    transport = script(*[refused(str(i)) for i in range(4)])
    memory = MemoryClient([A, B], http_client=transport.sync_client(), retries=2)
    with pytest.raises(TransportError) as failed:
        memory.healthz()
    assert hosts(transport) == ["replica-a", "replica-b", "replica-a", "replica-b"]
    assert len(sleeps) == 2  # one round free, then the policy's two retries, each after a backoff
    assert "after 4 attempts" in str(failed.value)


def test_one_url_behaves_as_before(script, sleeps):
    transport = script(refused("a"), refused("a"))
    memory = MemoryClient(A, http_client=transport.sync_client(), retries=1)
    with pytest.raises(TransportError):
        memory.healthz()
    assert hosts(transport) == ["replica-a", "replica-a"] and len(sleeps) == 1


@pytest.mark.anyio
async def test_the_async_client_fails_over_the_same_way(script, sleeps):
    transport = script(refused("a"), reply(200, HEALTH))
    async with AsyncMemoryClient([A, B], http_client=transport.async_client()) as memory:
        assert (await memory.healthz()).service == "memory"
        assert memory.base_url == B
    assert hosts(transport) == ["replica-a", "replica-b"] and sleeps == []


def test_base_urls_are_parsed_and_checked():
    assert base_urls_of(f" {A}/ ,{B}") == (A, B)
    assert base_urls_of([A]) == (A,)
    assert base_urls_of(None) == (None,)
    with pytest.raises(ValueError, match="at least one URL"):
        base_urls_of(" , ")


def test_a_not_ready_answer_is_that_replicas_answer(script, sleeps):
    """`/readyz` answering 503 is the replica's state, not a failure: it is returned, not failed over."""
    not_ready = {"ready": False, "service": "memory", "degraded": [], "checks": {"store": "loading"}}
    transport = script(reply(503, not_ready), reply(200, {**not_ready, "ready": True}))
    memory = MemoryClient([A, B], http_client=transport.sync_client())
    assert memory.readyz().ready is False
    assert hosts(transport) == ["replica-a"] and memory.base_url == A
