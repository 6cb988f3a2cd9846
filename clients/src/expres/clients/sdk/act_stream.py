"""`ActStream` and `AsyncActStream`: `/v1/act` over one websocket (`expres.schemas.act_stream`).

    with ExpresClient("http://127.0.0.1:8000", api_key=key) as robot, robot.act_stream() as stream:
        chunk = stream.act("put the mug on the plate", frame, episode_id="ep-1", step_index=0).actions

The same query and the same answer as `ExpresClient.act`, without an HTTP request per query: the frame
goes as bytes (raw pixels by default, no base64, no PNG encoding), the key once at the handshake. A
refused query raises the `APIError` that `POST /v1/act` would have (`ValidationFailed`, `RateLimited`,
...) and leaves the stream open. A broken connection is opened again and the query sent once more,
as the HTTP client retries `/v1/act` (the service keeps one frame per episode step, so a repeat
replaces it); a second failure raises `TransportError`.

The encoding of a query and the reading of its reply are shared by the sync and async streams; only
their sockets differ (`websockets.sync` and `websockets.asyncio`).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import ssl
from collections.abc import Mapping
from types import TracebackType
from typing import Any, Literal

import numpy as np
from pydantic import ValidationError
from typing_extensions import Self
from websockets.asyncio.client import ClientConnection as AsyncConnection
from websockets.asyncio.client import connect as async_connect
from websockets.exceptions import ConnectionClosed, InvalidStatus, WebSocketException
from websockets.sync.client import ClientConnection, connect

from expres.clients.sdk.errors import (
    APIError,
    ExpresError,
    PayloadTooLarge,
    RequestTimeout,
    TransportError,
    error_class,
)
from expres.clients.sdk.images import Frame, check_frame, encode_frame
from expres.clients.sdk.transport import USER_AGENT, plain
from expres.schemas.act_stream import ACT_STREAM_PATH, ActStreamReply, pack_query
from expres.schemas.common import ErrorResponse
from expres.schemas.inference import ActResponse, ActStreamHeader, ImageSpec

StreamFormat = Literal["raw", "png"]
_TIMEOUTS = (TimeoutError, asyncio.TimeoutError)  # the same class from Python 3.11 on
MESSAGE_TOO_BIG = 1009  # the websocket close code of a message over the server's size limit
METHOD = "WS"


def stream_url(base_url: str) -> str:
    """`http://host:8000` -> `ws://host:8000/v1/act/stream` (`https` -> `wss`)."""
    base = base_url.rstrip("/")
    for http, ws in (("https://", "wss://"), ("http://", "ws://")):
        if base.startswith(http):
            return ws + base[len(http) :] + ACT_STREAM_PATH
    if base.startswith(("ws://", "wss://")):
        return base + ACT_STREAM_PATH
    raise ValueError(f"base_url: expected an http(s):// or ws(s):// URL, got {base_url!r}")


def encode_query(
    instruction: str,
    image: Frame,
    *,
    state: Any = None,
    episode_id: str | None = None,
    step_index: int | None = None,
    record: bool = True,
    site: str | None = None,
    steer: bool | None = None,
    wire_format: StreamFormat = "raw",
) -> bytes:
    """The binary message of one query. A numpy frame goes as raw pixels (`wire_format="png"`: as a
    PNG file, smaller on a slow link); bytes as the PNG/JPEG file they are; a str or `ImageIn` as the
    file or pixels its base64 holds."""
    spec, frame = _frame_bytes(image, wire_format)
    header = ActStreamHeader(
        instruction=instruction,
        image=spec,
        state=plain(state),
        episode_id=episode_id,
        step_index=step_index,
        record=record,
        site=site,
        steer=steer,
    )
    return pack_query(header.model_dump_json(exclude_defaults=True).encode(), frame)


def _frame_bytes(image: Frame, wire_format: StreamFormat) -> tuple[ImageSpec, bytes | memoryview]:
    if isinstance(image, np.ndarray) and wire_format == "raw":
        pixels = check_frame(image)
        return ImageSpec(format="raw", shape=list(pixels.shape)), pixels.tobytes()
    if isinstance(image, bytes | bytearray | memoryview):
        return ImageSpec(format="auto"), image
    encoded = encode_frame(image, "png")
    return ImageSpec(format=encoded.format, shape=encoded.shape), base64.b64decode(encoded.data)


def read_reply(text: str | bytes, url: str) -> ActResponse:
    """The chunk of a reply, or the `APIError` its status says."""
    try:
        reply = ActStreamReply.model_validate_json(text)
    except ValidationError as exc:
        raise TransportError(f"{METHOD} {url}: not a stream reply: {exc}", method=METHOD, url=url) from exc
    if reply.status == 200 and reply.response is not None:
        return reply.response
    error = reply.error or ErrorResponse(detail=f"status {reply.status} with no error body")
    raise _api_error(reply.status, error, url, reply.retry_after_s)


def _api_error(status: int, body: ErrorResponse, url: str, retry_after_s: float | None) -> APIError:
    return error_class(status)(
        status_code=status,
        detail=body.detail,
        errors=body.errors or (),
        request_id=body.request_id,
        method=METHOD,
        url=url,
        retry_after_s=retry_after_s,
    )


def _refused(exc: InvalidStatus, url: str) -> APIError:
    """The handshake's HTTP refusal (401, 403, 503) as the error a route's status maps to."""
    response = exc.response
    try:
        body = ErrorResponse.model_validate_json(response.body or b"")
    except ValidationError:
        text = (response.body or b"").decode("utf-8", "replace").strip()
        body = ErrorResponse(detail=text[:500] or response.reason_phrase or "handshake refused")
    retry = response.headers.get("Retry-After")
    return _api_error(response.status_code, body, url, float(retry) if retry and retry.isdigit() else None)


def _broken(exc: BaseException, url: str, attempts: int) -> ExpresError:
    """A broken connection's error: `PayloadTooLarge` when the service closed it for a message over its
    size limit, else `TransportError` (`RequestTimeout` when a timeout ran out)."""
    # Only the service's own close: 1009 echoed back after this client refused a reply too large for
    # `max_message_bytes` is no refusal of the query.
    if (
        isinstance(exc, ConnectionClosed)
        and exc.rcvd is not None
        and exc.rcvd.code == MESSAGE_TOO_BIG
        and exc.rcvd_then_sent is not False
    ):
        reason = exc.rcvd.reason or "message too big"
        return PayloadTooLarge(
            status_code=413, detail=f"the service closed the stream: {reason}", method=METHOD, url=url
        )
    kind = RequestTimeout if isinstance(exc, _TIMEOUTS) else TransportError
    tries = f" (after {attempts} attempts)" if attempts > 1 else ""
    return kind(f"{METHOD} {url} failed{tries}: {type(exc).__name__}: {exc}", method=METHOD, url=url)


def _ssl_context(url: str, verify: bool | str) -> ssl.SSLContext | None:
    if not url.startswith("wss://"):
        return None
    if verify is False:
        context = ssl.create_default_context()
        context.check_hostname = False
        context.verify_mode = ssl.CERT_NONE
        return context
    return ssl.create_default_context(cafile=verify if isinstance(verify, str) else None)


class _StreamOptions:
    def __init__(
        self,
        base_url: str,
        *,
        api_key: str | None,
        open_timeout_s: float | None,
        timeout_s: float | None,
        headers: Mapping[str, str] | None,
        verify: bool | str,
        wire_format: StreamFormat,
        reconnects: int,
        max_message_bytes: int | None,
    ) -> None:
        if reconnects < 0:
            raise ValueError(f"reconnects: expected >= 0, got {reconnects}")
        self.url = stream_url(base_url)
        self.headers = {**(headers or {}), **({"Authorization": f"Bearer {api_key}"} if api_key else {})}
        self.open_timeout_s = open_timeout_s
        self.timeout_s = timeout_s
        self.ssl = _ssl_context(self.url, verify)
        self.wire_format = wire_format
        self.reconnects = reconnects
        self.max_message_bytes = max_message_bytes

    def connect_arguments(self) -> dict[str, Any]:
        return {
            "additional_headers": self.headers,
            "user_agent_header": USER_AGENT,
            "open_timeout": self.open_timeout_s,
            "compression": None,  # frames are raw pixels or PNG: deflate would cost more than it saves
            "max_size": self.max_message_bytes,
            "ssl": self.ssl,
        }


class ActStream:
    """A sync act stream; `ExpresClient.act_stream()` opens one with the client's URL, key and TLS
    settings. Not for use by several threads at once: open one stream per thread."""

    def __init__(self, base_url: str, **options: Any) -> None:
        self._options = _StreamOptions(base_url, **options)
        self._connection: ClientConnection | None = None
        self._connection = self._open()

    @property
    def url(self) -> str:
        return self._options.url

    def _open(self) -> ClientConnection:
        try:
            connection = connect(self.url, **self._options.connect_arguments())
        except InvalidStatus as exc:
            raise _refused(exc, self.url) from exc
        except (OSError, *_TIMEOUTS, WebSocketException) as exc:
            raise _broken(exc, self.url, 1) from exc
        # The stream owns the connection's lifetime (`close`), as a `with connect(...)` block would:
        # entering it says so to every websockets version.
        return connection.__enter__()

    def act(self, instruction: str, image: Frame, **query: Any) -> ActResponse:
        """`ExpresClient.act`'s arguments (`state`, `episode_id`, `step_index`, `record`, `site`, `steer`)."""
        message = encode_query(instruction, image, wire_format=self._options.wire_format, **query)
        attempts = 0
        while True:
            attempts += 1
            try:
                connection = self._connection or self._open()
            except TransportError:
                if attempts > self._options.reconnects:
                    raise
                continue
            self._connection = connection
            try:
                connection.send(message)
                text = connection.recv(timeout=self._options.timeout_s)
            except (ConnectionClosed, OSError, *_TIMEOUTS) as exc:
                self._drop()  # a reply still due would answer the next query: never reuse it
                failure = _broken(exc, self.url, attempts)
                if isinstance(failure, APIError) or attempts > self._options.reconnects:
                    raise failure from exc
                continue
            except BaseException:
                self._drop()  # interrupted between a query and its reply: the same
                raise
            return read_reply(text, self.url)

    def _drop(self) -> None:
        if self._connection is not None:
            with contextlib.suppress(OSError, WebSocketException):
                self._connection.close()
            self._connection = None

    def close(self) -> None:
        self._drop()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, value: BaseException | None, trace: TracebackType | None
    ) -> None:
        self.close()


class AsyncActStream:
    """The async act stream: `stream = await AsyncExpresClient.act_stream()`, or `async with` it."""

    def __init__(self, base_url: str, **options: Any) -> None:
        self._options = _StreamOptions(base_url, **options)
        self._connection: AsyncConnection | None = None
        self._turn = asyncio.Lock()  # one query and its reply at a time, whichever task asks

    @property
    def url(self) -> str:
        return self._options.url

    async def open(self) -> Self:
        if self._connection is None:
            self._connection = await self._open()
        return self

    async def _open(self) -> AsyncConnection:
        try:
            return await async_connect(self.url, **self._options.connect_arguments())
        except InvalidStatus as exc:
            raise _refused(exc, self.url) from exc
        except (OSError, *_TIMEOUTS, WebSocketException) as exc:
            raise _broken(exc, self.url, 1) from exc

    async def act(self, instruction: str, image: Frame, **query: Any) -> ActResponse:
        """Tasks sharing the stream take turns; a task cancelled while its reply is due leaves no reply
        behind for the next one (its connection is dropped)."""
        message = encode_query(instruction, image, wire_format=self._options.wire_format, **query)
        async with self._turn:
            return await self._act(message)

    async def _act(self, message: bytes) -> ActResponse:
        attempts = 0
        while True:
            attempts += 1
            try:
                connection = self._connection or await self._open()
            except TransportError:
                if attempts > self._options.reconnects:
                    raise
                continue
            self._connection = connection
            try:
                await connection.send(message)
                text = await asyncio.wait_for(connection.recv(), self._options.timeout_s)
            except (ConnectionClosed, OSError, *_TIMEOUTS) as exc:
                await self._drop()
                failure = _broken(exc, self.url, attempts)
                if isinstance(failure, APIError) or attempts > self._options.reconnects:
                    raise failure from exc
                continue
            except BaseException:  # cancelled between the query and its reply
                self._abandon()
                raise
            return read_reply(text, self.url)

    def _abandon(self) -> None:
        """Drop the connection without waiting (a cancelled task must not await its closing handshake)."""
        if self._connection is not None:
            self._connection.transport.abort()
            self._connection = None

    async def _drop(self) -> None:
        if self._connection is not None:
            with contextlib.suppress(OSError, WebSocketException):
                await self._connection.close()
            self._connection = None

    async def aclose(self) -> None:
        await self._drop()

    async def __aenter__(self) -> Self:
        return await self.open()

    async def __aexit__(
        self, kind: type[BaseException] | None, value: BaseException | None, trace: TracebackType | None
    ) -> None:
        await self.aclose()
