"""A store beside other writers: catch-up with the change feed, rows deleted behind the index."""

from __future__ import annotations

import logging

import pytest
from sqlalchemy import delete
from sqlalchemy.exc import OperationalError

from expres.schemas.memory import BatchRequest, RetrieveRequest
from expres.services.memory.db import experiences
from expres.services.memory.retrieval import build_batches, retrieve
from tests.support.memory import ENCODER, basis


def test_catch_up_applies_another_writers_rows_on_postgresql_and_nothing_on_sqlite(
    make_store, make_item, database_url, tmp_path
):
    writer = make_store()
    # On PostgreSQL the same database (a second replica); on SQLite its own file, which nobody else writes.
    reader = make_store(data_dir=tmp_path / "replica")
    written = writer.insert(
        [
            make_item(basis(0), success=True, episode_id="ep-a"),
            make_item(basis(1), success=False, episode_id="ep-b"),
        ]
    ).ids
    assert writer.catch_up() == 0  # its own write was applied after its commit
    if database_url is None:
        assert reader.catch_up() == 0
        assert reader.buffer_size("success") == reader.buffer_size("failure") == 0
        return
    assert reader.buffer_size("success") == 0  # not yet: the reader has not read the feed
    assert reader.catch_up() == 2  # one change per written id
    assert sorted(reader.indexes["success"].rows.row_of) == [written[0]]
    assert sorted(reader.indexes["failure"].rows.row_of) == [written[1]]
    assert reader.catch_up() == 0  # at the feed's head


def _delete_behind_the_index(store, experience_id: int) -> None:
    """What a replica sees within its lag: the row is gone from the database, the hit still indexed."""
    with store.engine.begin() as connection:
        connection.execute(delete(experiences).where(experiences.c.id == experience_id))


def test_a_hit_deleted_behind_the_index_is_left_out_of_retrieved_records(make_store, make_item):
    store = make_store()
    ids = store.insert([make_item(basis(i), success=True, episode_id=f"ep-{i}") for i in range(3)]).ids
    _delete_behind_the_index(store, ids[0])
    request = RetrieveRequest(
        queries=[basis(0)], encoder_id=ENCODER, k=3, buffers=["success"], include_records=True
    )
    hits = retrieve(store, request).results[0].success.hits
    assert sorted(hit.id for hit in hits) == ids[1:]
    assert all(hit.record is not None and hit.record.id == hit.id for hit in hits)


def _near_first_axis(offset_axis: int) -> list[float]:
    vector = basis(0)
    vector[offset_axis] = 0.5  # still close to basis(0): a positive similarity to the anchor
    return vector


def test_a_drawn_experience_deleted_behind_the_index_is_left_out_of_its_batch(make_store, make_item):
    store = make_store(success_capacity=20, failure_capacity=20)
    vectors = [basis(0), basis(0)] + [_near_first_axis(axis) for axis in range(1, 5)]
    successes = store.insert(
        [make_item(vector, success=True, episode_id=f"s-{i}") for i, vector in enumerate(vectors)]
    ).ids
    store.insert([make_item(vector, success=False, episode_id=f"f-{i}") for i, vector in enumerate(vectors)])
    _delete_behind_the_index(store, successes[1])  # the anchor's nearest success
    request = BatchRequest(
        anchor_ids=[successes[0]], encoder_id=ENCODER, k=3, n_success=3, n_failure=2, seed=0
    )
    (batch,) = build_batches(store, request).batches
    drawn = [sample.record.id for sample in batch.successes]
    assert drawn and successes[1] not in drawn
    assert len(batch.failures) == 2


def test_a_write_whose_catch_up_fails_is_acknowledged_and_the_failure_logged(
    make_store, make_item, database_url, monkeypatch, caplog
):
    if database_url is None:
        pytest.skip("SQLite has no change feed to catch up with")
    store = make_store()

    def database_gone() -> int:
        raise OperationalError(
            "SELECT seq FROM experience_changes", {}, Exception("server closed the connection")
        )

    monkeypatch.setattr(store, "_catch_up_locked", database_gone)
    with caplog.at_level(logging.WARNING, logger="expres.memory"):
        written = store.insert([make_item(basis(0), success=True, episode_id="ep-a")]).ids
    assert [record.id for record in store.get_many(written)] == written  # committed: nothing lost
    (message,) = [record.getMessage() for record in caplog.records if "catch-up" in record.getMessage()]
    assert message.startswith("catch-up after a committed write failed (the feed will retry): ")
    assert "server closed the connection" in message


def test_catch_up_reads_more_touched_rows_than_one_query_chunk(make_store, make_item, database_url, tmp_path):
    if database_url is None:
        pytest.skip("SQLite has no change feed to catch up with")
    writer = make_store(success_capacity=1500)
    reader = make_store(data_dir=tmp_path / "replica", success_capacity=1500)
    written = writer.insert([make_item(success=True, episode_id=f"ep-{i}") for i in range(1001)]).ids
    assert reader.catch_up() == 1001  # the touched ids are read 1,000 at a time
    assert sorted(reader.indexes["success"].rows.row_of) == sorted(written)
    assert reader.buffer_size("success") == 1001  # each once
    assert reader.verify() == {}


def test_a_store_opened_on_a_database_with_a_change_feed_starts_at_its_head(
    make_store, make_item, database_url, tmp_path
):
    writer = make_store()
    writer.insert([make_item(basis(i), success=True, episode_id=f"ep-{i}") for i in range(3)])
    reopened = make_store(data_dir=tmp_path / "restarted")  # PostgreSQL: the same database, read at start-up
    if database_url is not None:
        assert reopened.buffer_size("success") == 3  # read in the start-up snapshot ...
    assert reopened.catch_up() == 0  # ... so the feed has nothing left to apply
    writer.insert([make_item(basis(4), success=False, episode_id="ep-later")])
    assert reopened.catch_up() == (0 if database_url is None else 1)
