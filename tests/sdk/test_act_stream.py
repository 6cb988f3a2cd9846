"""The SDK's act stream against the inference app served by uvicorn on loopback (a real websocket):
the same chunks as `ExpresClient.act`, each refusal the `APIError` of its status with the stream left
open, a broken connection opened again once, and the encoding and reading shared by sync and async."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import uvicorn

from expres.clients.runtime import ActQuery as RuntimeQuery
from expres.clients.runtime import client_act
from expres.clients.sdk import (
    AsyncExpresClient,
    ExpresClient,
    PayloadTooLarge,
    RateLimited,
    TransportError,
    Unauthorized,
    ValidationFailed,
)
from expres.clients.sdk.act_stream import encode_query, read_reply, stream_url
from expres.schemas.act_stream import unpack_query
from expres.schemas.inference import ActStreamHeader
from expres.services.inference.config import InferenceSettings
from expres.services.inference.main import create_app
from expres.services.policy.embedded import load_policy
from tests.support.policy import INSTRUCTION, make_tiny_checkpoint, random_frame

KEY = "sdk-stream-key-0000000000000000000"
MAX_MESSAGE = 64 * 1024  # a 48 x 48 frame fits, a 256 x 256 one does not


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    root = tmp_path_factory.mktemp("sdk-stream")
    settings = InferenceSettings(
        data_dir=root / "inference",
        api_key=KEY,
        memory_url=f"http://127.0.0.1:{_free_port()}",  # no memory: sites named, nothing routed
        adapter_poll_s=3600.0,
        steering="off",
        auto_adapt=False,
    )
    app = create_app(settings, policy=load_policy(make_tiny_checkpoint(Path(root) / "checkpoint")))
    port = _free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_config=None, ws_max_size=MAX_MESSAGE)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(timeout=30)


def test_a_stream_answers_what_act_answers(url: str) -> None:
    frame = random_frame(4)
    with ExpresClient(url, api_key=KEY) as robot:
        posted = robot.act(INSTRUCTION, frame, site="kitchen")
        with robot.act_stream() as raw, robot.act_stream(wire_format="png") as png:
            for stream in (raw, png):
                answer = stream.act(INSTRUCTION, frame, site="kitchen")
                assert answer.actions == posted.actions and answer.route == posted.route
            assert raw.act(INSTRUCTION, frame, episode_id="sdk-ep", step_index=0).episode_id == "sdk-ep"
            # The robot runtime drives a stream as it drives the client.
            query = RuntimeQuery(INSTRUCTION, frame, None, "sdk-ep", 4, site="kitchen")
            chunk = client_act(raw)(query)
            assert chunk.actions.tolist() == np.asarray(posted.actions, dtype=np.float32).tolist()
            assert chunk.site == "kitchen" and chunk.execute_steps == posted.execute_steps

    async def streamed() -> list[list[float]]:
        async with AsyncExpresClient(url, api_key=KEY) as robot:
            stream = await robot.act_stream()
            try:
                return (await stream.act(INSTRUCTION, frame, site="kitchen")).actions
            finally:
                await stream.aclose()

    assert asyncio.run(streamed()) == posted.actions


def test_a_refused_query_raises_its_error_and_the_stream_stays_open(url: str) -> None:
    with ExpresClient(url, api_key=KEY) as robot, robot.act_stream() as stream:
        with pytest.raises(ValidationFailed) as refused:
            stream.act(INSTRUCTION, b"not a picture")
        assert refused.value.fields == ["image"] and refused.value.method == "WS"
        assert refused.value.url == stream_url(url) and refused.value.request_id
        connection = stream._connection
        assert stream.act(INSTRUCTION, random_frame(1)).batch_size == 1
        assert stream._connection is connection  # the same websocket answered


def test_the_handshake_refuses_a_wrong_key_and_an_absent_service(url: str) -> None:
    with ExpresClient(url, api_key="wrong") as robot, pytest.raises(Unauthorized, match="invalid or revoked"):
        robot.act_stream()
    absent = f"http://127.0.0.1:{_free_port()}"
    with (
        ExpresClient(absent, api_key=KEY) as nobody,
        pytest.raises(TransportError, match="WS ws://127.0.0.1"),
    ):
        nobody.act_stream()


def test_a_broken_connection_is_opened_again_once(url: str) -> None:
    with ExpresClient(url, api_key=KEY) as robot:
        with robot.act_stream() as stream:
            assert stream._connection is not None
            stream._connection.close()  # as a restart or a network cut leaves it
            assert stream.act(INSTRUCTION, random_frame(1)).batch_size == 1
        with robot.act_stream(reconnects=0) as stream:
            assert stream._connection is not None
            stream._connection.close()
            with pytest.raises(TransportError, match="ConnectionClosed"):
                stream.act(INSTRUCTION, random_frame(1))
            assert stream.act(INSTRUCTION, random_frame(1)).batch_size == 1  # the next query opens anew


def test_a_message_over_the_servers_limit_is_payload_too_large(url: str) -> None:
    with ExpresClient(url, api_key=KEY) as robot, robot.act_stream() as stream:
        with pytest.raises(PayloadTooLarge) as refused:
            stream.act(INSTRUCTION, random_frame(1, size=256))  # 196 kB of raw pixels
        assert refused.value.status_code == 413
        assert stream.act(INSTRUCTION, random_frame(1)).batch_size == 1


def test_a_query_message_carries_the_header_and_the_frame_bytes() -> None:
    frame = random_frame(2)
    header, pixels = unpack_query(
        encode_query(INSTRUCTION, frame, state=np.arange(3.0), episode_id="e", step_index=2)
    )
    parsed = ActStreamHeader.model_validate_json(bytes(header))
    assert parsed.image.format == "raw" and parsed.image.shape == [48, 48, 3]
    assert parsed.state == [0.0, 1.0, 2.0] and (parsed.episode_id, parsed.step_index) == ("e", 2)
    assert bytes(pixels) == frame.tobytes()
    assert stream_url("https://robots.example:8443/") == "wss://robots.example:8443/v1/act/stream"
    with pytest.raises(ValueError, match="base_url"):
        stream_url("ftp://x")


def test_a_reply_becomes_the_chunk_or_the_error_its_status_names() -> None:
    limited = {"status": 429, "error": {"detail": "rate limit", "request_id": "r1"}, "retry_after_s": 2.0}
    with pytest.raises(RateLimited) as refused:
        read_reply(json.dumps(limited), "ws://x/v1/act/stream")
    assert refused.value.retry_after_s == 2.0 and refused.value.request_id == "r1"
    with pytest.raises(TransportError, match="not a stream reply"):
        read_reply("<html>", "ws://x/v1/act/stream")


def test_a_cancelled_async_query_leaves_no_reply_for_the_next(url: str) -> None:
    first, second = random_frame(5), random_frame(6)
    with ExpresClient(url, api_key=KEY) as robot:
        expected = robot.act(INSTRUCTION, second, site="kitchen").actions

    async def run() -> list[list[float]]:
        async with AsyncExpresClient(url, api_key=KEY) as robot:
            stream = await robot.act_stream()
            try:
                connection = stream._connection
                assert connection is not None
                receive = connection.recv

                async def cancelled_once() -> Any:
                    connection.recv = receive  # type: ignore[method-assign]
                    raise asyncio.CancelledError  # the caller's deadline, after the query went out

                connection.recv = cancelled_once  # type: ignore[method-assign]
                with pytest.raises(asyncio.CancelledError):
                    await stream.act(INSTRUCTION, first, site="kitchen")
                # Two tasks at once take turns on the new connection; each gets its own frame's chunk.
                answers = await asyncio.gather(
                    stream.act(INSTRUCTION, second, site="kitchen"),
                    stream.act(INSTRUCTION, second, site="kitchen"),
                )
                return [row for answer in answers for row in answer.actions]
            finally:
                await stream.aclose()

    assert asyncio.run(run()) == expected + expected
