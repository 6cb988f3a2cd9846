"""Running the SDK against an app in the same process, for tests.

Starlette's `TestClient` runs an ASGI app in-process with its lifespan, but from Starlette 1.x on it
is an `httpx2.Client` when `httpx2` is installed, not the `httpx.Client` the SDK takes. This transport
bridges the two: an `httpx.Client` whose requests go through the TestClient. (For async code,
`httpx.ASGITransport(app)` already is such a transport; it does not run the lifespan.)

    with TestClient(create_app(settings)) as app_client:
        memory = MemoryClient(http_client=in_process_client(app_client))
"""

from __future__ import annotations

from typing import Any, Protocol

import httpx

# Recomputed by the TestClient for the request it actually sends.
_HOP_HEADERS = frozenset({"host", "content-length", "transfer-encoding"})


class _Answer(Protocol):
    @property
    def status_code(self) -> int: ...

    @property
    def content(self) -> bytes: ...

    @property
    def headers(self) -> Any: ...


class _RequestSender(Protocol):
    def request(self, method: str, url: str, *, headers: Any, content: bytes) -> _Answer: ...


class InProcessTransport(httpx.BaseTransport):
    """An httpx transport that hands each request to a TestClient-like object (anything with
    `request(method, url, headers=, content=)` answering `status_code`, `headers`, `content`)."""

    def __init__(self, app_client: _RequestSender) -> None:
        self._app_client = app_client

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        headers = [(k, v) for k, v in request.headers.multi_items() if k.lower() not in _HOP_HEADERS]
        answer = self._app_client.request(
            request.method, request.url.raw_path.decode("ascii"), headers=headers, content=request.read()
        )
        return httpx.Response(
            answer.status_code,
            headers=list(answer.headers.multi_items()),
            content=answer.content,
            request=request,
        )


def in_process_client(app_client: _RequestSender, base_url: str = "http://testserver") -> httpx.Client:
    """An `httpx.Client` for the SDK whose requests are served by `app_client` (e.g. a TestClient)."""
    return httpx.Client(base_url=base_url, transport=InProcessTransport(app_client))
