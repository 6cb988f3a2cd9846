"""Text from a request turned into values: base64 payloads (camera frames, adapter files) -> bytes, and
decimal counters (cursors, lengths) -> ints, or a 422 naming the field.

pybase64 (SIMD) instead of the standard library: with `base64.b64decode`, decoding a 224x224 raw frame
(200 kB of base64) is a sizeable share of a /v1/act round trip; with pybase64 it is negligible.
"""

from __future__ import annotations

import binascii

import pybase64

from expres.services.common.exceptions import InvalidInputError


def decode_base64(data: str, field: str, pad: bool = False) -> bytes:
    """Strict base64 (no stray characters); `pad` accepts data whose trailing `=` were dropped."""
    if pad:
        data = data + "=" * (-len(data) % 4)
    try:
        return pybase64.b64decode(data, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise InvalidInputError(field, f"not valid base64 ({exc})") from exc


def decimal(text: str) -> int | None:
    """The value of a plain ASCII decimal (`"42"`), else None. `str.isdigit` alone is not enough: it is
    true for "²" or Arabic-Indic digits, which `int` then refuses or reads as another number."""
    return int(text) if text.isascii() and text.isdigit() else None
