"""The benchmarks' lean HTTP client (the standard library's `http.client` on one kept-alive connection),
and the HTTP stack's floor (a no-op app under the services' own server).

A server's overhead is what a request costs beyond the work it asks for. Measured through httpx (the
SDK's client) it would include the client-side Python of every request, time the server never sees, so the benchmarks time the server through this client and report httpx beside it.

Part of that overhead is the server stack itself, whatever the app does: uvicorn (uvloop, httptools)
reading the request and writing the response. `NoopServer` runs an ASGI app that answers `{}` at once
under the same uvicorn, so a benchmark can print that floor beside a service's own requests: what is
left between the two is the framework's and the service's.
"""

from __future__ import annotations

import http.client
import sys
from dataclasses import dataclass
from urllib.parse import urlsplit

from starlette.types import Receive, Scope, Send

from expres.clients.supervisor import ServiceProcess

JSON = {"content-type": "application/json"}
_EMPTY_OBJECT = b"{}"


async def noop_app(scope: Scope, receive: Receive, send: Send) -> None:
    """Answers every HTTP request 200 `{}` without reading its body."""
    if scope["type"] != "http":
        return
    headers = [(b"content-type", b"application/json"), (b"content-length", b"2")]
    await send({"type": "http.response.start", "status": 200, "headers": headers})
    await send({"type": "http.response.body", "body": _EMPTY_OBJECT})


@dataclass
class NoopServer(ServiceProcess):
    """`noop_app` under uvicorn as a child process (a `ServiceProcess`: free loopback port, log file,
    start and stop), with the services' server settings: uvicorn's defaults (uvloop and httptools when
    installed), no access log. A `with` block starts it and stops it."""

    name: str = "noop"

    def command(self) -> list[str]:
        command = [sys.executable, "-m", "uvicorn", f"{__name__}:noop_app", "--host", self.host]
        return command + [
            "--port",
            str(self.port),
            "--lifespan",
            "off",
            "--no-access-log",
            "--log-level",
            "warning",
        ]

    def __enter__(self) -> NoopServer:
        self.start(wait_for="/", timeout_s=60)
        return self

    def __exit__(self, *_: object) -> None:
        self.stop()


class KeepAliveClient:
    def __init__(self, url: str, timeout_s: float = 60.0) -> None:
        address = urlsplit(url)
        if address.hostname is None or address.port is None:
            raise ValueError(f"expected a URL like http://127.0.0.1:8000, got {url!r}")
        self._connection = http.client.HTTPConnection(address.hostname, address.port, timeout=timeout_s)

    def post(self, path: str, body: bytes) -> bytes:
        """POSTs a JSON body and returns the response body; a non-2xx answer raises RuntimeError."""
        self._connection.request("POST", path, body=body, headers=JSON)
        return self._answer(path)

    def get(self, path: str) -> bytes:
        """GETs `path` and returns the response body; a non-2xx answer raises RuntimeError."""
        self._connection.request("GET", path)
        return self._answer(path)

    def _answer(self, path: str) -> bytes:
        answer = self._connection.getresponse()
        content = answer.read()
        if not 200 <= answer.status < 300:
            raise RuntimeError(f"{path} answered {answer.status}: {content[:200]!r}")
        return content

    def close(self) -> None:
        self._connection.close()

    def __enter__(self) -> KeepAliveClient:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()
