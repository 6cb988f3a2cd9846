"""The benchmarks' lean HTTP client: the standard library's `http.client` on one kept-alive connection.

A server's overhead is what a request costs beyond the work it asks for. Measured through httpx (the
SDK's client) it would include the client-side Python of every request, time the server never sees, so the benchmarks time the server through this client and report httpx beside it.
"""

from __future__ import annotations

import http.client
from urllib.parse import urlsplit

JSON = {"content-type": "application/json"}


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
