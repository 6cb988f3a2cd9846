"""Camera frames for request bodies (schemas/src/expres/schemas/inference.py `ImageIn`), without any heavy library.

A numpy uint8 (H, W, 3) frame goes as a base64 PNG when Pillow is installed (lossless and smaller on
the wire) and as base64 raw pixels with their shape otherwise; bytes are taken as an encoded PNG/JPEG
file, a str as its base64, an `ImageIn` as it is.
"""

from __future__ import annotations

import base64
import io
from typing import Literal

import numpy as np

from expres.schemas.inference import ImageIn
from expres.schemas.memory import EncoderFrame

Frame = np.ndarray | bytes | str | ImageIn
WireFormat = Literal["png", "raw"]


def png_available() -> bool:
    try:
        import PIL.Image  # noqa: F401
    except ImportError:
        return False
    return True


def check_frame(pixels: np.ndarray, what: str = "image") -> np.ndarray:
    """The frame as a C-contiguous uint8 (H, W, 3) array; a ValueError saying what is wrong otherwise."""
    array = np.asarray(pixels)
    if array.ndim != 3 or array.shape[2] != 3 or array.shape[0] < 1 or array.shape[1] < 1:
        raise ValueError(f"{what}: expected a uint8 array of shape (H, W, 3), got shape {array.shape}")
    if array.dtype != np.uint8:
        raise ValueError(f"{what}: expected dtype uint8 (0..255 RGB), got {array.dtype}; convert it first")
    return np.ascontiguousarray(array)


def encode_frame(frame: Frame, wire_format: WireFormat = "png", what: str = "image") -> ImageIn:
    """The `ImageIn` of a frame; `wire_format` applies to arrays (PNG falls back to raw without Pillow)."""
    if isinstance(frame, ImageIn):
        return frame
    if isinstance(frame, str):
        return ImageIn(data=frame, format="auto", shape=None)
    if isinstance(frame, bytes | bytearray | memoryview):
        return ImageIn(data=base64.b64encode(bytes(frame)).decode("ascii"), format="auto", shape=None)
    pixels = check_frame(frame, what)
    if wire_format == "png" and png_available():
        return ImageIn(data=base64.b64encode(_png(pixels)).decode("ascii"), format="png", shape=None)
    return ImageIn(
        data=base64.b64encode(pixels.tobytes()).decode("ascii"), format="raw", shape=list(pixels.shape)
    )


def encoder_frame(pixels: np.ndarray) -> EncoderFrame:
    """The memory's record of the frame an embedding was computed from (uint8 (H, W, 3))."""
    array = check_frame(pixels, "frame")
    height, width, _ = array.shape
    return EncoderFrame(height=height, width=width, data=base64.b64encode(array.tobytes()).decode("ascii"))


def frame_array(frame: EncoderFrame) -> np.ndarray:
    """uint8 (H, W, 3) of a stored frame."""
    return np.frombuffer(frame.pixel_bytes(), np.uint8).reshape(frame.height, frame.width, 3)


def _png(pixels: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    # Level 1: most of the size gain for a fraction of the time of the default level 6.
    Image.fromarray(pixels).save(buffer, format="PNG", compress_level=1)
    return buffer.getvalue()
