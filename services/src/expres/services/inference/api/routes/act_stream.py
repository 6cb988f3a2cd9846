"""`WS /v1/act/stream`: `/v1/act` over one websocket (the message format: `expres.schemas.act_stream`).

FastAPI's dependencies do not run for a plain websocket route, so the handshake authenticates with the
app's authenticator itself. Every message looks the key up again (the authenticator's cache makes that
cheap), so a revoked key's stream is answered 401 and closed, and a new role or site binding applies at
once; each message draws on the key's `act` budget as `POST /v1/act` does.
The HTTP middlewares pass websockets through: each message gets its own request id, its own metrics
sample (method `WS`) and, when refused, its own log line, here.
"""

from __future__ import annotations

import json
import logging
import time
import uuid
from typing import Any

from fastapi import APIRouter
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from starlette.exceptions import HTTPException
from starlette.websockets import WebSocket, WebSocketDisconnect

from expres.schemas.act_stream import ACT_STREAM_PATH, MalformedMessage, unpack_query
from expres.schemas.common import ErrorResponse
from expres.schemas.inference import ActQuery, ActRequest, ActStreamHeader, ImageField
from expres.services.common.auth import LOCAL_ADMIN, Authenticator, Caller, RouteAccess, bearer_token
from expres.services.common.errors import Answer, answer_of, error_response
from expres.services.common.exceptions import InvalidInputError
from expres.services.common.logs import current_request_id, reset_request_id, set_request_id
from expres.services.common.metrics import HttpMetrics
from expres.services.inference.api.deps import loaded_service
from expres.services.inference.images import FrameBytes
from expres.services.inference.service import InferenceService

router = APIRouter()
access_logger = logging.getLogger("expres.access")
error_logger = logging.getLogger("expres.errors")
# The roles and rate budget of `POST /v1/act`.
ACCESS = RouteAccess(frozenset({"robot", "operator", "admin"}), audit=False, limit="act")
INTERNAL_ERROR: Answer = (500, "internal server error", None, None)


async def act_stream(websocket: WebSocket) -> None:
    app = websocket.app
    key = _Key(websocket)
    try:
        caller = await key.caller()
        ACCESS.admit(caller, None)  # the roles; the rate budget is drawn per message
        service = loaded_service(websocket)
    except Exception as exc:
        answer = answer_of(exc)
        if answer is None:
            raise
        await _deny(websocket, answer)
        return
    await websocket.accept()
    limiter = getattr(app.state, "limiter", None)
    metrics: HttpMetrics = app.state.metrics
    service_name: str = app.state.service_name
    max_bytes: int = app.state.settings.max_request_bytes
    answered = 0
    opened = time.perf_counter()
    access_logger.info("stream opened", extra={"path": ACT_STREAM_PATH, "caller": caller.name})
    try:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                break
            started = time.perf_counter()
            token = set_request_id(uuid.uuid4().hex)
            status = 500  # until a reply says otherwise (a cancelled query is counted as one)
            try:
                status, reply, still_valid = await _reply(message, service, key, limiter, max_bytes)
                await websocket.send_text(reply)
            finally:
                elapsed = time.perf_counter() - started
                metrics.requests.labels(service_name, "WS", ACT_STREAM_PATH, str(status)).inc()
                metrics.latency.labels(service_name, "WS", ACT_STREAM_PATH).observe(elapsed)
                reset_request_id(token)
            answered += 1
            if not still_valid:  # the key was revoked while the stream was open: the 401 said so
                await websocket.close(code=1008, reason="the key is no longer valid")
                break
    except WebSocketDisconnect:
        pass
    finally:
        access_logger.info(
            "stream closed",
            extra={
                "path": ACT_STREAM_PATH,
                "caller": caller.name,
                "messages": answered,
                "duration_ms": round((time.perf_counter() - opened) * 1000, 3),
            },
        )


class _Key:
    """The key presented at the handshake, looked up again for every query: a revocation, a new role or
    a new site binding reaches an open stream as it reaches HTTP requests (within `auth_cache_s`)."""

    def __init__(self, websocket: WebSocket) -> None:
        self.websocket = websocket
        self.authenticator: Authenticator | None = getattr(websocket.app.state, "authenticator", None)
        self.token = bearer_token(websocket)

    async def caller(self) -> Caller:
        if self.authenticator is None:
            return LOCAL_ADMIN
        return await self.authenticator.caller(self.websocket, self.token)


router.add_websocket_route(ACT_STREAM_PATH, act_stream)


async def _deny(websocket: WebSocket, answer: Answer) -> None:
    """The handshake refused with the HTTP status and error body a route would answer; a server
    without the denial-response extension gets a policy-violation close instead."""
    token = set_request_id(uuid.uuid4().hex)
    try:
        await websocket.send_denial_response(error_response(*answer))
    except RuntimeError:
        await websocket.close(code=1008, reason=f"{answer[0]}: {answer[1]}"[:120])
    finally:
        reset_request_id(token)
    access_logger.info("stream refused", extra={"path": ACT_STREAM_PATH, "status": answer[0]})


async def _reply(
    message: Any, service: InferenceService, key: _Key, limiter: Any, max_bytes: int
) -> tuple[int, str, bool]:
    """(status, the reply's JSON, whether the key still holds) of one message; never raises for any
    input."""
    try:
        caller = await key.caller()
    except Exception as exc:
        answer = answer_of(exc)
        if answer is None:
            raise
        return answer[0], _error_reply(answer), answer[0] != 401  # only a refused key ends the stream
    try:
        ACCESS.admit(caller, limiter)  # before the message is parsed, as a route does before the body
        query, image = _query(message, max_bytes)
        if caller.site is not None:  # a robot bound to a site acts there, whatever it names
            query = query.model_copy(update={"site": caller.site_for(query.site)})
        response = await service.act(query, image, bound_site=caller.site)
    except Exception as exc:
        answer = answer_of(exc)
        if answer is None:
            error_logger.exception("unhandled error", extra={"path": ACT_STREAM_PATH})
            answer = INTERNAL_ERROR
        status = answer[0]
        access_logger.info(
            "stream message refused", extra={"path": ACT_STREAM_PATH, "status": status, "detail": answer[1]}
        )
        return status, _error_reply(answer), True
    return 200, '{"status":200,"response":' + response.model_dump_json() + "}", True


def _error_reply(answer: Answer) -> str:
    status, detail, errors, headers = answer
    body = ErrorResponse(detail=detail, errors=errors, request_id=current_request_id())
    retry = (headers or {}).get("Retry-After")
    reply = {"status": status, "error": body.model_dump(exclude_none=True, mode="json")}
    if retry is not None:
        reply["retry_after_s"] = float(retry)
    return json.dumps(reply)


def _query(message: Any, max_bytes: int) -> tuple[ActQuery, ImageField | FrameBytes]:
    payload = message.get("bytes")
    text = message.get("text")
    size = len(payload) if payload is not None else len((text or "").encode())
    if size > max_bytes:
        raise HTTPException(413, f"message of {size} bytes is over the limit of {max_bytes} bytes")
    if payload is not None:
        try:
            header_json, frame = unpack_query(payload)
        except MalformedMessage as exc:
            raise InvalidInputError("message", str(exc)) from exc
        header = _parse(ActStreamHeader, header_json, "header")
        if not len(frame):
            raise InvalidInputError("image", "no frame bytes after the header")
        return header, FrameBytes(frame, header.image)
    request = _parse(ActRequest, (text or "").encode(), "body")
    return request, request.image


def _parse(model: type[ActStreamHeader] | type[ActRequest], data: bytes | memoryview, what: str) -> Any:
    try:
        return model.model_validate_json(bytes(data))
    except ValidationError as exc:
        if any(error["type"] == "json_invalid" for error in exc.errors()):
            raise InvalidInputError(what, "not a JSON object") from exc
        # The client's fault, answered 422 as a route's body is (a ValidationError elsewhere is a bug).
        raise RequestValidationError(exc.errors(include_url=False, include_input=False)) from exc
