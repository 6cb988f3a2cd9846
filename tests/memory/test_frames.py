"""Experiences' encoder-input frames: stored with their experience in its transaction, read back by id,
deleted with it (by id, by episode, by the archive purge), never read by retrieval, listing, the index
rebuild or replication; the endpoint and its validation."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine, event, func, select

from expres.clients.sdk.images import encoder_frame, frame_array
from expres.schemas.memory import EncoderFrame
from expres.services.memory.config import MemorySettings
from expres.services.memory.db import experience_frames
from expres.services.memory.index import RowFilter
from expres.services.memory.main import create_app
from tests.support.memory import DIM, basis, experience_payload


def pixels(seed: int, height: int = 8, width: int = 10) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, size=(height, width, 3), dtype=np.uint8)


def stored_frame_ids(store) -> list[int]:
    with store.engine.connect() as connection:
        query = select(experience_frames.c.experience_id).order_by(experience_frames.c.experience_id)
        return list(connection.execute(query).scalars())


def test_frames_are_stored_with_their_experiences_and_read_back_in_request_order(make_store, make_item):
    store = make_store()
    framed = [pixels(0), pixels(1, height=12, width=8)]
    ids = store.insert(
        [
            make_item(frame=encoder_frame(framed[0])),
            make_item(),  # stored without a frame
            make_item(frame=encoder_frame(framed[1]), success=False),
        ]
    ).ids
    answer = store.frames([ids[2], 999_999, ids[1], ids[0], ids[2]])
    assert [stored.id for stored in answer.frames] == [ids[2], ids[0]]  # each id once
    np.testing.assert_array_equal(frame_array(answer.frames[0].frame), framed[1])
    np.testing.assert_array_equal(frame_array(answer.frames[1].frame), framed[0])
    assert answer.missing == [999_999, ids[1]]
    assert store.stats().frames == 2 and store.stats().total == 3
    # Embedding and labels only: the frames are reported by their count.
    assert store.stats().bytes_per_experience == 8 * 4 + 28 * 4 + 3 * 4 + 9 * 4


def test_deleting_an_experience_or_its_episode_deletes_its_frames(make_store, make_item):
    store = make_store()
    ids = store.insert(
        [
            make_item(episode_id="a", frame=encoder_frame(pixels(0))),
            make_item(episode_id="a", step_index=1, frame=encoder_frame(pixels(1))),
            make_item(episode_id="b", frame=encoder_frame(pixels(2))),
        ]
    ).ids
    store.delete(ids[0])
    assert stored_frame_ids(store) == ids[1:]
    assert store.delete_episode("a") == 1
    assert stored_frame_ids(store) == ids[2:]
    assert store.frames(ids).missing == ids[:2] and store.stats().frames == 1


def test_an_archived_experience_keeps_its_frame_until_the_archive_purges_it(make_store, make_item):
    store = make_store(success_capacity=1, archive_retention=1)
    first, second = store.insert([make_item(frame=encoder_frame(pixels(i))) for i in range(2)]).ids
    assert store.get(first).placement == "archived"
    np.testing.assert_array_equal(frame_array(store.frames([first]).frames[0].frame), pixels(0))
    third = store.insert([make_item(frame=encoder_frame(pixels(2)))]).ids[0]  # archives second: purges first
    assert [e.id for e in store.list(placement="archived").items] == [second]
    assert stored_frame_ids(store) == [second, third]


def test_an_insert_whose_transaction_fails_leaves_neither_experiences_nor_frames(
    make_store, make_item, monkeypatch
):
    store = make_store()

    def fail(*_args, **_kwargs):
        raise RuntimeError("the database went away")

    monkeypatch.setattr(store, "_archive_overflow", fail)  # after the frames are written
    with pytest.raises(RuntimeError):
        store.insert([make_item(frame=encoder_frame(pixels(0)))])
    assert store.list().total == 0 and stored_frame_ids(store) == [] and store.stats().frames == 0


def test_frames_survive_a_restart_and_are_read_in_chunks(make_store, make_item, monkeypatch):
    import expres.services.memory.store as store_module

    store = make_store(success_capacity=10)
    ids = store.insert([make_item(frame=encoder_frame(pixels(i))) for i in range(5)]).ids
    store.close()
    monkeypatch.setattr(store_module, "ID_CHUNK", 2)
    answer = make_store(success_capacity=10).frames(ids)
    assert [stored.id for stored in answer.frames] == ids and answer.missing == []
    for index, stored in enumerate(answer.frames):
        np.testing.assert_array_equal(frame_array(stored.frame), pixels(index))


def test_retrieval_listing_replication_and_the_index_rebuild_never_read_the_frames(make_store, make_item):
    reads: list[str] = []

    def record(_connection, _cursor, statement, *_args) -> None:
        if statement.lstrip().upper().startswith("SELECT"):
            reads.append(statement)

    store = make_store()
    ids = store.insert([make_item(basis(i), frame=encoder_frame(pixels(i))) for i in range(3)]).ids
    store.close()
    event.listen(Engine, "before_cursor_execute", record)
    try:
        store = make_store()  # rebuilds and verifies the indexes
        store.search("success", np.asarray([basis(0)], dtype=np.float32), 2, RowFilter())
        store.candidates("success", RowFilter())
        store.summaries("success", ids)
        store.get_many(ids)
        store.list(include_embedding=True)
        store.verify()
        # On PostgreSQL another replica's write, which this one applies from the change feed.
        make_store().insert([make_item(basis(3), frame=encoder_frame(pixels(3)))])
        store.catch_up()
    finally:
        event.remove(Engine, "before_cursor_execute", record)
    assert reads and not [statement for statement in reads if "experience_frames" in statement]


@pytest.fixture
def client(tmp_path):
    settings = MemorySettings(data_dir=tmp_path, embedding_dim=DIM, success_capacity=10, failure_capacity=10)
    with TestClient(create_app(settings)) as test_client:
        yield test_client


def frame_payload(array: np.ndarray) -> dict[str, object]:
    return encoder_frame(array).model_dump()


def test_the_endpoint_returns_the_stored_frames_and_lists_the_others_as_missing(client):
    framed = pixels(0, height=80, width=80)  # the policy's encoder input
    items = [
        experience_payload(basis(0), frame=frame_payload(framed)),
        experience_payload(basis(1), episode_id="e2"),
    ]
    response = client.post("/v1/experiences", json={"items": items})
    assert response.status_code == 201, response.text
    ids = response.json()["ids"]
    answer = client.post("/v1/experiences/frames", json={"ids": [*ids, 424242]})
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert [stored["id"] for stored in body["frames"]] == [ids[0]] and body["missing"] == [ids[1], 424242]
    frame = body["frames"][0]["frame"]
    assert (frame["height"], frame["width"]) == (80, 80)
    assert base64.b64decode(frame["data"]) == framed.tobytes()
    assert client.get("/v1/stats").json()["frames"] == 1
    assert "frame" not in client.get(f"/v1/experiences/{ids[0]}").json()  # records never carry it
    assert client.delete(f"/v1/experiences/{ids[0]}").status_code == 200
    assert client.post("/v1/experiences/frames", json={"ids": ids[:1]}).json() == {
        "frames": [],
        "missing": ids[:1],
    }


def _frame(height: int, width: int, data: str) -> dict[str, object]:
    return {"height": height, "width": width, "data": data}


def _base64(size: int) -> str:
    return base64.b64encode(bytes(size)).decode()


# Each case in one app: validation is the same on either backend, and an app per case costs a second.
BAD_FRAMES = [
    (_frame(8, 8, _base64(8 * 8 * 3 - 3)), "items.0.frame", "holds 189 bytes"),
    (_frame(8, 9, _base64(8 * 8 * 3)), "items.0.frame", "8 x 9 x 3"),
    (_frame(8, 8, "not base64!" * 4), "items.0.frame.data", "base64"),
    (_frame(8, 8, _base64(192)[:-1]), "items.0.frame.data", "base64"),
    (_frame(4, 8, _base64(4 * 8 * 3)), "items.0.frame.height", "greater than or equal to 8"),
    (_frame(8, 257, ""), "items.0.frame.width", "less than or equal to 256"),
    ({**_frame(8, 8, _base64(192)), "channels": 3}, "items.0.frame.channels", "not permitted"),
    ("AAAA", "items.0.frame", "valid dictionary"),
]
BAD_FRAME_REQUESTS = [
    ({"ids": []}, "ids"),
    ({"ids": list(range(65))}, "ids"),
    ({"ids": [2**64]}, "ids.0"),
    ({"ids": [-1]}, "ids.0"),
    ({}, "ids"),
    ({"ids": [1], "with": "pixels"}, "with"),
]


def test_a_bad_frame_is_a_422_naming_the_field_and_nothing_is_stored(client):
    for frame, field, message in BAD_FRAMES:
        response = client.post("/v1/experiences", json={"items": [experience_payload(basis(0), frame=frame)]})
        assert response.status_code == 422, (frame, response.text)
        error = response.json()["errors"][0]
        assert error["field"] == field and message in error["message"], (frame, error)
    assert client.get("/v1/stats").json()["total"] == 0


def test_the_frames_request_is_validated_naming_the_field(client):
    for body, field in BAD_FRAME_REQUESTS:
        response = client.post("/v1/experiences/frames", json=body)
        assert response.status_code == 422, (body, response.text)
        assert response.json()["errors"][0]["field"] == field, (body, response.text)


def test_the_largest_frames_answer_holds_64_frames_of_the_largest_size(client):
    """64 frames of 256x256 are about 17 MB each way: the insert's own body limit takes them."""
    items = [
        experience_payload(basis(i % DIM), step_index=i, frame=frame_payload(pixels(i, 256, 256)))
        for i in range(64)
    ]
    response = client.post("/v1/experiences", json={"items": items})
    assert response.status_code == 201, response.text
    ids = response.json()["ids"]
    answer = client.post("/v1/experiences/frames", json={"ids": ids})
    assert 16_000_000 < len(answer.content) < 18_000_000
    body = answer.json()
    assert len(body["frames"]) == 64 and body["missing"] == []
    last = EncoderFrame.model_validate(body["frames"][-1]["frame"])
    np.testing.assert_array_equal(frame_array(last), pixels(63, 256, 256))
    with client.app.state.store.engine.connect() as connection:
        assert connection.execute(select(func.count()).select_from(experience_frames)).scalar_one() == 64


def test_experience_inserts_have_a_body_limit_of_their_own(tmp_path):
    """An episode with its frames (~26 kB an experience here) may pass the other routes' limit
    (EXPRES_MAX_REQUEST_BYTES) up to EXPRES_MAX_EXPERIENCE_BYTES, so a long demonstration is stored whole."""
    settings = MemorySettings(
        data_dir=tmp_path,
        embedding_dim=DIM,
        success_capacity=200,
        failure_capacity=10,
        max_request_bytes=1_000_000,
        max_experience_bytes=4_000_000,
    )
    frame = frame_payload(pixels(0, 80, 80))
    with TestClient(create_app(settings)) as client:
        items = [experience_payload(basis(i % DIM), step_index=i, frame=frame) for i in range(100)]
        assert 1_000_000 < len(json.dumps({"items": items})) < 4_000_000
        response = client.post("/v1/experiences", json={"items": items})
        assert response.status_code == 201, response.text[:300]
        assert client.get("/v1/stats").json()["frames"] == 100
        assert client.post("/v1/experiences", json={"items": items * 2}).status_code == 413
        # Every other route keeps the service's limit.
        big = {
            "queries": [basis(0)],
            "encoder_id": "x",
            "filters": {"exclude_episode_ids": ["e" * 150] * 10_000},
        }
        assert len(json.dumps(big)) > 1_000_000
        assert client.post("/v1/retrieve", json=big).status_code == 413
