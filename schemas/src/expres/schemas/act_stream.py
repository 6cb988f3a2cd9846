"""The `/v1/act/stream` websocket: one connection, many queries, no HTTP request per query.

A robot that queries at 10-50 Hz pays each HTTP request's fixed cost (parsing, routing, auth, the JSON
body's base64 frame) on every query; on the stream it pays the handshake once. The handshake
authenticates as every route does (`Authorization: Bearer <key>`); each query then draws on the key's
`act` rate budget as `POST /v1/act` does.

A query is one websocket message:
- binary: a 4-byte big-endian header length N, N bytes of UTF-8 JSON (an `ActStreamHeader`: the
  `/v1/act` fields, with `image` saying how the frame bytes are read), then the frame bytes (a PNG or
  JPEG file, or raw H x W x 3 uint8 pixels, row-major RGB);
- text: a `/v1/act` JSON body (`ActRequest`, the frame in base64), for clients without binary framing.

Each query gets one text reply, in order: an `ActStreamReply` whose `status` is the HTTP status the same
query would have had on `POST /v1/act`, with `response` (200) or `error` (the `ErrorResponse` body).
A refused query leaves the connection open; the stream closes only on a protocol error (a message over
the size limit) or when either side closes it.
"""

from __future__ import annotations

import struct

from pydantic import BaseModel, Field

from expres.schemas.common import ErrorResponse
from expres.schemas.inference import ActResponse

ACT_STREAM_PATH = "/v1/act/stream"
_LENGTH = struct.Struct(">I")
MAX_HEADER_BYTES = 64 * 1024  # a header is a query's fields: far below this


class ActStreamReply(BaseModel):
    """The reply to one stream message."""

    status: int = Field(description="The HTTP status the same query has on `POST /v1/act`.")
    response: ActResponse | None = Field(None, description="The action chunk (status 200).")
    error: ErrorResponse | None = Field(None, description="What was wrong (status >= 400).")
    retry_after_s: float | None = Field(None, description="429 and 503: when to send again.")


class MalformedMessage(ValueError):
    """A binary message whose framing is wrong (too short, or a header length beyond the message)."""


def pack_query(header_json: bytes, frame: bytes | memoryview) -> bytes:
    """A binary query message: the header's JSON bytes and the frame's bytes."""
    if len(header_json) > MAX_HEADER_BYTES:
        raise ValueError(f"header: {len(header_json)} bytes, at most {MAX_HEADER_BYTES}")
    return b"".join((_LENGTH.pack(len(header_json)), header_json, frame))


def unpack_query(message: bytes) -> tuple[memoryview, memoryview]:
    """(header JSON bytes, frame bytes) of a binary query message, without copying either."""
    view = memoryview(message)
    if len(view) < _LENGTH.size:
        raise MalformedMessage(f"a binary message starts with a 4-byte header length; got {len(view)} bytes")
    (length,) = _LENGTH.unpack_from(view)
    if length > MAX_HEADER_BYTES:
        raise MalformedMessage(f"header length {length} is over the limit of {MAX_HEADER_BYTES} bytes")
    if _LENGTH.size + length > len(view):
        raise MalformedMessage(
            f"header length {length} runs past the message's {len(view) - _LENGTH.size} bytes"
        )
    return view[_LENGTH.size : _LENGTH.size + length], view[_LENGTH.size + length :]
