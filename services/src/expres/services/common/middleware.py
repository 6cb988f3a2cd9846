"""Pure-ASGI middlewares: request ids + access log + metrics, and the request-body size limit.

They are written against ASGI directly (not `BaseHTTPMiddleware`) so that streaming bodies are counted
as they arrive and the per-request overhead stays in the microseconds the memory service needs.
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid
from collections.abc import Mapping
from typing import Any

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from expres.services.common.encoding import decimal
from expres.services.common.logs import current_request_id, reset_request_id, set_request_id
from expres.services.common.metrics import HttpMetrics

access_logger = logging.getLogger("expres.access")
error_logger = logging.getLogger("expres.errors")

REQUEST_ID_HEADER = "x-request-id"
# A caller's id is reused only if it is short and harmless in a log line and a header.
_VALID_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key == name:
            return value.decode("latin-1")
    return None


class RequestContextMiddleware:
    """Gives each request an id (the caller's `X-Request-ID` if valid, else a new one), returns it in
    the response header, logs one access line and records the Prometheus metrics by route template."""

    def __init__(self, app: ASGIApp, service: str, metrics: HttpMetrics) -> None:
        self.app = app
        self.service = service
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        offered = _header(scope, REQUEST_ID_HEADER.encode())
        request_id = offered if offered and _VALID_REQUEST_ID.match(offered) else uuid.uuid4().hex
        token = set_request_id(request_id)
        started = time.perf_counter()
        status = {"code": 500, "sent": False}

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                status["sent"] = True
                headers = list(message.get("headers", []))
                headers.append((REQUEST_ID_HEADER.encode(), request_id.encode()))
                message = {**message, "headers": headers}
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception:
            # Answered here rather than by Starlette's outer error middleware, which runs after the
            # request id is gone; the traceback is logged, the client gets no internals.
            error_logger.exception("unhandled error", extra={"path": scope.get("path")})
            if not status["sent"]:
                await _send_json(
                    send_with_id, 500, {"detail": "internal server error", "request_id": request_id}
                )
        finally:
            elapsed = time.perf_counter() - started
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            method = scope.get("method", "")
            self.metrics.requests.labels(self.service, method, template, str(status["code"])).inc()
            self.metrics.latency.labels(self.service, method, template).observe(elapsed)
            access_logger.info(
                "request",
                extra={
                    "method": method,
                    "path": scope.get("path"),
                    "route": template,
                    "status": status["code"],
                    "duration_ms": round(elapsed * 1000, 3),
                },
            )
            reset_request_id(token)


class BodySizeLimitMiddleware:
    """Refuses request bodies over the limit with 413, from `Content-Length` when given and by counting
    streamed chunks otherwise. `overrides` maps a path prefix to its own limit (adapter uploads)."""

    def __init__(self, app: ASGIApp, max_bytes: int, overrides: Mapping[str, int] | None = None) -> None:
        self.app = app
        self.max_bytes = max_bytes
        # Longest prefix first, so `/v1/adapters/x` picks the adapters limit over a `/v1` one.
        self.overrides = sorted((overrides or {}).items(), key=lambda item: -len(item[0]))

    def limit_for(self, path: str) -> int:
        for prefix, limit in self.overrides:
            if path.startswith(prefix):
                return limit
        return self.max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope.get("path", ""))
        declared = _header(scope, b"content-length")
        length = None if declared is None else decimal(declared)
        if length is not None and length > limit:
            await _send_json(send, 413, _too_large(limit))
            return
        received = 0

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    # FastAPI re-raises HTTPException from body parsing unchanged, so this becomes
                    # the handler's 413 answer.
                    raise HTTPException(413, _too_large(limit)["detail"])
            return message

        await self.app(scope, counting_receive, send)


def _too_large(limit: int) -> dict[str, Any]:
    return {
        "detail": f"request body larger than the limit of {limit} bytes",
        "request_id": current_request_id(),
    }


async def _send_json(send: Send, status: int, body: dict[str, Any]) -> None:
    payload = json.dumps({key: value for key, value in body.items() if value is not None}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(payload)).encode()),
            ],
        }
    )
    await send({"type": "http.response.body", "body": payload})
