"""Fixtures of the SDK tests: a scripted httpx transport (a transport, not a fake server) and sleeps
that are recorded instead of waited."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import httpx
import pytest

Reply = httpx.Response | Exception


@dataclass
class ScriptedTransport:
    """Answers each request with the next scripted reply (an exception is raised as the transport's
    failure) and records every request it saw."""

    replies: list[Reply]
    requests: list[httpx.Request] = field(default_factory=list)

    def handle(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        reply = self.replies.pop(0)
        if isinstance(reply, Exception):
            raise reply
        # A fresh response each time: one scripted reply may be served several times.
        return httpx.Response(reply.status_code, headers=reply.headers, content=reply.content)

    def sync_client(self) -> httpx.Client:
        return httpx.Client(base_url="http://memory.test", transport=httpx.MockTransport(self.handle))

    def async_client(self) -> httpx.AsyncClient:
        return httpx.AsyncClient(base_url="http://memory.test", transport=httpx.MockTransport(self.handle))


def reply(status: int, body: Any = None, headers: dict[str, str] | None = None) -> httpx.Response:
    content = b"" if body is None else (body if isinstance(body, bytes) else json.dumps(body).encode())
    return httpx.Response(
        status, content=content, headers={"content-type": "application/json", **(headers or {})}
    )


@pytest.fixture
def script() -> Callable[..., ScriptedTransport]:
    return lambda *replies: ScriptedTransport(list(replies))


@pytest.fixture
def sleeps(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[float]]:
    """The waits the clients asked for, sync and async; nothing actually sleeps."""
    waited: list[float] = []

    async def no_async_wait(seconds: float) -> None:
        waited.append(seconds)

    monkeypatch.setattr("expres.clients.sdk.transport.time.sleep", waited.append)
    monkeypatch.setattr("expres.clients.sdk.transport.asyncio.sleep", no_async_wait)
    yield waited


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"
