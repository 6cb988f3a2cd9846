"""`POST /v1/act` and the OpenVLA `POST /act` through TestClient, with every input error."""

from __future__ import annotations

import base64
import io
import json

import json_numpy
import numpy as np
import pytest
from PIL import Image

from tests.support.policy import CHUNK, INSTRUCTION, STATE_DIM, png_b64, random_frame, raw_image


def act(client, **fields):
    body = {"instruction": INSTRUCTION, "image": png_b64(random_frame(0)), **fields}
    return client.post("/v1/act", json=body)


def test_act_returns_a_chunk_with_timings(inference, policy):
    answer = act(inference, state=[0.1] * STATE_DIM)
    assert answer.status_code == 200, answer.text
    body = answer.json()
    chunk = np.asarray(body["actions"])
    assert chunk.shape == (CHUNK, 7)
    assert body["chunk_size"] == CHUNK and body["adapter_id"] is None
    assert body["checkpoint_id"] == policy.checkpoint_id and body["batch_size"] >= 1
    timing = body["timing"]
    assert timing["total_ms"] >= timing["infer_ms"] > 0 and timing["decode_ms"] > 0
    # The served chunk is the policy's own answer on the same (resized) frame.
    frame = np.asarray(Image.fromarray(random_frame(0)).resize((224, 224), Image.Resampling.BILINEAR))
    direct = policy.infer({"image": frame, "instruction": INSTRUCTION, "state": [0.1] * STATE_DIM})
    np.testing.assert_allclose(chunk, direct, atol=1e-5)


def jpeg_b64(pixels: np.ndarray) -> str:
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="JPEG")
    return base64.b64encode(buffer.getvalue()).decode()


@pytest.mark.parametrize(
    "image",
    [
        png_b64(random_frame(1, 224)),
        {"data": jpeg_b64(random_frame(2, 64)), "format": "jpeg"},
        raw_image(random_frame(3, 224)),
        raw_image(np.zeros((30, 50, 3), np.uint8)),  # another size and aspect: resized
        png_b64(random_frame(4, 224)).rstrip("="),  # unpadded base64
    ],
)
def test_image_encodings_and_sizes(inference, image):
    assert act(inference, image=image).status_code == 200


@pytest.mark.parametrize(
    ("image", "fragment"),
    [
        ("not base64 !!", "not valid base64"),
        ("", "at least 1 character"),
        (base64.b64encode(b"GIF89a....").decode(), "not a PNG or JPEG"),
        (base64.b64encode(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40).decode(), "corrupt PNG"),
        (
            {"data": base64.b64encode(b"\x00" * 10).decode(), "format": "raw", "shape": [8, 8, 3]},
            "needs 192 bytes",
        ),
        ({"data": "AAAA", "format": "raw"}, "needs its shape"),
        ({"data": "AAAA", "format": "raw", "shape": [4, 4, 4]}, "expected [H >= 1, W >= 1, 3]"),
        ({"data": png_b64(random_frame(0)), "format": "jpeg"}, "declared format 'jpeg'"),
        (png_b64(np.zeros((4, 4, 3), np.uint8)), "too small"),
    ],
)
def test_bad_images_are_422_naming_the_field(inference, image, fragment):
    answer = act(inference, image=image)
    assert answer.status_code == 422, answer.text
    assert fragment in answer.json()["detail"]
    assert answer.json()["errors"][0]["field"].startswith("image")


def test_decompression_bomb_is_refused_before_decoding(make_inference):
    client = make_inference(max_image_pixels=100 * 100)
    # 2000 x 2000 black PNG: a few kB on the wire, 12 MB once decoded.
    bomb = png_b64(np.zeros((2000, 2000, 3), np.uint8))
    answer = act(client, image=bomb)
    assert answer.status_code == 422
    assert "over the limit of 10000 pixels" in answer.json()["detail"]
    assert act(client, image=raw_image(np.zeros((200, 200, 3), np.uint8))).status_code == 422


@pytest.mark.parametrize(
    ("fields", "field"),
    [
        ({"instruction": None}, "instruction"),
        ({"instruction": "   "}, "instruction"),
        ({"image": None}, "image"),
        ({"state": [0.0] * (STATE_DIM + 1)}, "state"),
        ({"state": [1e39] * STATE_DIM}, "state"),  # finite JSON, infinite as float32 (the long fuzz run)
        ({"episode_id": "ep-1"}, "step_index"),
        ({"episode_id": "bad/id", "step_index": 0}, "episode_id"),
        ({"step_index": -1}, "step_index"),
        ({"unknown": 1}, "unknown"),
    ],
)
def test_bad_fields_are_422(inference, fields, field):
    body = {"instruction": INSTRUCTION, "image": png_b64(random_frame(0)), **fields}
    body = {key: value for key, value in body.items() if value is not None}
    answer = inference.post("/v1/act", json=body)
    assert answer.status_code == 422, answer.text
    assert field in answer.json()["detail"]


def test_openvla_contract(inference, policy):
    frame = random_frame(5, 224)
    answer = inference.post("/act", content=json_numpy.dumps({"image": frame, "instruction": INSTRUCTION}))
    assert answer.status_code == 200, answer.text
    action = json_numpy.loads(answer.text)
    assert isinstance(action, np.ndarray) and action.shape == (7,)
    np.testing.assert_allclose(
        action, policy.infer({"image": frame, "instruction": INSTRUCTION})[0], atol=1e-5
    )
    # The double-encoded fallback is answered double-encoded.
    encoded = {"encoded": json_numpy.dumps({"image": frame, "instruction": INSTRUCTION, "unnorm_key": "x"})}
    answer = inference.post("/act", json=encoded)
    assert answer.status_code == 200
    np.testing.assert_allclose(json_numpy.loads(json.loads(answer.text)), action)


@pytest.mark.parametrize(
    ("body", "fragment"),
    [
        (b"{not json", "not a JSON"),
        (json_numpy.dumps({"instruction": INSTRUCTION}).encode(), "image: field required"),
        (
            json_numpy.dumps({"image": np.zeros((8, 8, 3), np.float32), "instruction": "x"}).encode(),
            "dtype uint8",
        ),
        (
            json_numpy.dumps({"image": np.zeros((8, 8), np.uint8), "instruction": "x"}).encode(),
            "shape (H, W, 3)",
        ),
        (json_numpy.dumps({"image": [1, 2], "instruction": "x"}).encode(), "json_numpy uint8 array"),
        (json.dumps({"encoded": "x", "other": 1}).encode(), "no other fields"),
        (json.dumps([1, 2]).encode(), "expected an object"),
    ],
)
def test_openvla_errors_are_http_errors(inference, body, fragment):
    answer = inference.post("/act", content=body)
    assert answer.status_code == 422, answer.text
    assert fragment in answer.json()["detail"]


def test_concurrent_requests_share_forward_passes(make_inference):
    """Eight requests in flight at once are batched together (and each gets its own answer)."""
    import concurrent.futures

    client = make_inference(max_batch_size=8, max_batch_wait_ms=200)
    frames = [random_frame(10 + i) for i in range(8)]
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(lambda f: act(client, image=png_b64(f)).json(), frames))
    assert max(answer["batch_size"] for answer in answers) > 1
    solo = [act(client, image=png_b64(f)).json() for f in frames]
    for batched, alone in zip(answers, solo, strict=True):
        assert alone["batch_size"] == 1  # a lone client does not wait for company
        np.testing.assert_allclose(batched["actions"], alone["actions"], atol=1e-5)
