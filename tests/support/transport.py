"""A scripted httpx transport (a transport, not a fake server) for the clients' tests, and the JSON
replies it serves."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import httpx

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
