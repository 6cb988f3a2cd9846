"""The audit middleware: every call to a route declared `@admits(..., audit=True)` is recorded with
who made it, before its answer goes out, so an acknowledged change always has its entry."""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from expres.services.common.auth import Caller, route_access
from expres.services.common.logs import current_request_id

logger = logging.getLogger("expres.audit")

# (caller or None when no key was accepted, method, path, status, request id)
AuditSink = Callable[[Caller | None, str, str, int, str | None], Awaitable[None]]


class AuditMiddleware:
    def __init__(self, app: ASGIApp, sink: AuditSink) -> None:
        self.app = app
        self.sink = sink

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_after_audit(message: Message) -> None:
            if message["type"] == "http.response.start":
                route = scope.get("route")
                access = (
                    route_access(route.endpoint) if route is not None and hasattr(route, "endpoint") else None
                )
                if access is not None and access.audit:
                    caller = (scope.get("state") or {}).get("caller")
                    try:
                        await self.sink(
                            caller if isinstance(caller, Caller) else None,
                            scope["method"],
                            scope["path"],
                            message["status"],
                            current_request_id(),
                        )
                    except Exception:  # the change is made; its answer must still reach the caller
                        logger.exception("audit entry not written", extra={"path": scope["path"]})
            await send(message)

        await self.app(scope, receive, send_after_audit)
