"""Frames on the wire: PNG when Pillow is there, raw pixels with their shape when it is not."""

from __future__ import annotations

import base64
import io
import sys

import numpy as np
import pytest
from PIL import Image

from expres.clients.sdk.images import encode_frame
from expres.schemas.inference import ImageIn

FRAME = np.random.default_rng(0).integers(0, 256, size=(5, 7, 3), dtype=np.uint8)


def test_an_array_goes_as_a_lossless_png() -> None:
    image = encode_frame(FRAME)
    assert image.format == "png" and image.shape is None
    decoded = np.asarray(Image.open(io.BytesIO(base64.b64decode(image.data))))
    np.testing.assert_array_equal(decoded, FRAME)


def test_raw_carries_the_shape_and_the_row_major_pixels() -> None:
    image = encode_frame(FRAME, "raw")
    assert image.format == "raw" and image.shape == [5, 7, 3]
    assert base64.b64decode(image.data) == FRAME.tobytes()
    # A non-contiguous view is sent as the pixels it shows, not the buffer behind it.
    view = FRAME[:, ::2]
    assert base64.b64decode(encode_frame(view, "raw").data) == np.ascontiguousarray(view).tobytes()


def test_without_pillow_arrays_fall_back_to_raw(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "PIL", None)
    monkeypatch.setitem(sys.modules, "PIL.Image", None)
    image = encode_frame(FRAME)
    assert image.format == "raw" and image.shape == [5, 7, 3]


def test_files_and_base64_strings_pass_through() -> None:
    assert encode_frame(b"\x89PNG...").data == base64.b64encode(b"\x89PNG...").decode()
    assert encode_frame("aGVsbG8=") == ImageIn(data="aGVsbG8=", format="auto", shape=None)
    given = ImageIn(data="aGVsbG8=", format="jpeg", shape=None)
    assert encode_frame(given) is given


@pytest.mark.parametrize(
    ("frame", "message"),
    [
        (FRAME.astype(np.float32), "dtype uint8"),
        (FRAME[:, :, :2], r"shape \(H, W, 3\)"),
        (FRAME[0], "got shape"),
    ],
)
def test_frames_that_are_not_rgb_uint8_are_refused_with_the_reason(frame: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        encode_frame(frame, what="frames.2")
