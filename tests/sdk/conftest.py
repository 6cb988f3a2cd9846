"""Fixtures of the SDK tests: a scripted httpx transport (tests/support/transport.py: a transport, not a
fake server) and sleeps that are recorded instead of waited."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from tests.support.transport import ScriptedTransport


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
