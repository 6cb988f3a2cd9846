"""Camera frames from request bodies: base64 PNG/JPEG/raw -> uint8 (S, S, 3), with every bad input a 422;
and from stream messages, where the same bytes come without base64 (`FrameBytes`).

The pixel count is checked against the limit from the header (PNG/JPEG) or the declared shape (raw)
before anything is decompressed, so a small file that inflates to gigabytes never gets the chance.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
from PIL import Image, UnidentifiedImageError

from expres.schemas.inference import ImageField, ImageIn, ImageSpec
from expres.services.common.encoding import decode_base64
from expres.services.common.exceptions import InvalidInputError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SIGNATURE = b"\xff\xd8\xff"


@dataclass(frozen=True)
class FrameBytes:
    """A frame's bytes as they came, with how to read them (a `/v1/act/stream` binary message)."""

    payload: bytes | memoryview
    spec: ImageSpec

    @property
    def size(self) -> int:
        return len(self.payload)


def decode_image(image: ImageField | FrameBytes, field: str, max_pixels: int, size: int) -> np.ndarray:
    """The frame as uint8 (size, size, 3): decoded, converted to RGB, resized when it has another size."""
    payload: bytes | memoryview
    if isinstance(image, FrameBytes):
        spec, payload = image.spec, image.payload
    else:
        spec = image if isinstance(image, ImageIn) else ImageIn.model_validate({"data": image})
        payload = decode_base64(spec.data, field, pad=True)
    if spec.format == "raw":
        assert spec.shape is not None  # ImageIn's validator guarantees it
        pixels = _raw(payload, spec.shape, field, max_pixels)
    else:
        pixels = _file(payload, spec.format, field, max_pixels)
    return resize(pixels, size)


def resize(pixels: np.ndarray, size: int) -> np.ndarray:
    if pixels.shape[0] == size and pixels.shape[1] == size:
        return np.ascontiguousarray(pixels)
    resized = Image.fromarray(pixels).resize((size, size), Image.Resampling.BILINEAR)
    return np.asarray(resized, dtype=np.uint8)


def encode_png(pixels: np.ndarray) -> bytes:
    """A uint8 (H, W, 3) array as PNG bytes (clients, tests and benchmarks build requests with it)."""
    buffer = io.BytesIO()
    Image.fromarray(np.asarray(pixels, dtype=np.uint8)).save(buffer, format="PNG", compress_level=1)
    return buffer.getvalue()


def check_pixels(pixels: np.ndarray, field: str, max_pixels: int) -> np.ndarray:
    """An array given directly (the OpenVLA contract): uint8 (H, W, 3) within the pixel limit."""
    if not isinstance(pixels, np.ndarray):
        raise InvalidInputError(
            field, f"expected a json_numpy uint8 array of shape (H, W, 3), got {type(pixels).__name__}"
        )
    if pixels.dtype != np.uint8:
        raise InvalidInputError(field, f"expected dtype uint8, got {pixels.dtype}")
    if pixels.ndim != 3 or pixels.shape[2] != 3 or pixels.shape[0] < 1 or pixels.shape[1] < 1:
        raise InvalidInputError(field, f"expected shape (H, W, 3), got {tuple(pixels.shape)}")
    _check_size(pixels.shape[0], pixels.shape[1], field, max_pixels)
    return pixels


def _raw(payload: bytes | memoryview, shape: list[int], field: str, max_pixels: int) -> np.ndarray:
    height, width, _ = shape
    _check_size(height, width, field, max_pixels)
    expected = height * width * 3
    if len(payload) != expected:
        raise InvalidInputError(
            field, f"raw image of shape {shape} needs {expected} bytes, got {len(payload)}"
        )
    return np.frombuffer(payload, dtype=np.uint8).reshape(height, width, 3)


def _file(payload: bytes | memoryview, declared: str, field: str, max_pixels: int) -> np.ndarray:
    payload = bytes(payload)  # a file is small; PIL and the signature check want bytes
    kind = (
        "png" if payload.startswith(PNG_SIGNATURE) else "jpeg" if payload.startswith(JPEG_SIGNATURE) else None
    )
    if kind is None:
        raise InvalidInputError(
            field, "not a PNG or JPEG file; for raw pixels send format `raw` with their shape [H, W, 3]"
        )
    if declared != "auto" and declared != kind:
        raise InvalidInputError(field, f"declared format {declared!r} but the data is a {kind.upper()} file")
    try:
        with Image.open(io.BytesIO(payload)) as opened:
            width, height = opened.size
            _check_size(height, width, field, max_pixels)
            rgb = opened.convert("RGB")  # decodes: only after the size check
            return np.asarray(rgb, dtype=np.uint8)
    except InvalidInputError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise InvalidInputError(field, f"corrupt {kind.upper()} image ({exc})") from exc


def _check_size(height: int, width: int, field: str, max_pixels: int) -> None:
    if height * width > max_pixels:
        raise InvalidInputError(
            field, f"image of {width}x{height} pixels is over the limit of {max_pixels} pixels"
        )
    if height < 8 or width < 8:
        raise InvalidInputError(
            field, f"image of {width}x{height} pixels is too small; expected at least 8x8"
        )
