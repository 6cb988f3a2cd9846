"""The store core: FIFO buffers, archive, weights, k rule, validation, durability of the index."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from services.common.exceptions import ConflictError, InvalidInputError, NotFoundError
from services.memory.index import RowFilter
from services.memory.store import default_k
from tests.memory.conftest import DIM, basis


def test_fifo_keeps_the_newest_within_capacity_and_archives_the_rest(make_store, make_item):
    store = make_store()
    inserted = store.insert([make_item(success=True) for _ in range(3)]).ids
    second = store.insert([make_item(success=True) for _ in range(4)])
    assert second.archived_ids == inserted[:2]  # the two oldest leave the full buffer
    buffer_ids = sorted(store.indexes["success"].rows.row_of)
    assert buffer_ids == [inserted[2], *second.ids]
    archived = store.get(inserted[0])
    assert archived.placement == "archived"  # nothing is lost
    assert store.list(placement="archived").total == 2
    assert store.verify() == {}


def test_an_insert_larger_than_the_buffer_keeps_only_its_newest(make_store, make_item):
    store = make_store(failure_capacity=3)
    result = store.insert([make_item(success=False) for _ in range(5)])
    assert result.archived_ids == result.ids[:2]
    assert sorted(store.indexes["failure"].rows.row_of) == result.ids[2:]


def test_evicted_experiences_are_not_retrieved(make_store, make_item):
    store = make_store(success_capacity=2)
    old = store.insert([make_item(basis(0))]).ids[0]
    store.insert([make_item(basis(1)), make_item(basis(2))])
    found = store.search("success", np.asarray([basis(0)], dtype=np.float32), 2, RowFilter())
    assert old not in found.ids[0]


def test_archive_retention_purges_the_oldest_archived(make_store, make_item):
    store = make_store(success_capacity=1, archive_retention=2)
    ids = store.insert([make_item() for _ in range(5)]).ids
    assert [e.id for e in store.list(placement="archived").items] == ids[2:4]
    with pytest.raises(NotFoundError):
        store.get(ids[0])


def test_temporal_weights_decay_per_cycle(make_store, make_item):
    store = make_store(decay_lambda=0.1)
    store.insert([make_item(basis(0))])
    store.advance_cycle()
    store.advance_cycle()
    store.insert([make_item(basis(1))])
    found = store.search("success", np.asarray([[1, 1, 0, 0, 0, 0, 0, 0]], dtype=np.float32), 2, RowFilter())
    weights = store.weights(found.cycles[0])
    assert sorted(weights.tolist()) == pytest.approx([math.exp(-0.2), 1.0])


@pytest.mark.parametrize(
    ("size", "k"), [(0, 0), (1, 1), (9, 1), (10, 1), (20, 2), (49, 4), (50, 5), (10_000, 5)]
)
def test_default_k_is_min_5_tenth_of_buffer_at_least_1(size, k):
    assert default_k(size) == k


def test_explicit_k_is_clamped_to_the_buffer(make_store, make_item):
    store = make_store()
    store.insert([make_item() for _ in range(3)])
    found = store.search("success", np.ones((1, DIM), dtype=np.float32), 50, RowFilter())
    assert found.k == 3 and found.ids.shape == (1, 3)


def test_search_is_exact_and_filters_apply(make_store, make_item):
    store = make_store(success_capacity=100)
    rng = np.random.default_rng(0)
    vectors = rng.normal(size=(60, DIM))
    items = [make_item(v.tolist(), task="mug" if i % 2 else "bowl") for i, v in enumerate(vectors)]
    ids = np.asarray(store.insert(items).ids)
    query = rng.normal(size=(1, DIM)).astype(np.float32)
    query /= np.linalg.norm(query)
    unit = vectors / np.linalg.norm(vectors, axis=1, keepdims=True)
    expected = ids[np.argsort(-(unit @ query[0]))[:5]]
    assert store.search("success", query, 5, RowFilter()).ids[0].tolist() == expected.tolist()
    mugs = store.search("success", query, 5, RowFilter(task="mug"))
    assert all(store.get(int(i)).task == "mug" for i in mugs.ids[0])
    assert store.search("success", query, 5, RowFilter(task="nothing")).ids.shape == (1, 0)


def test_embeddings_are_stored_unit_norm(make_store, make_item):
    store = make_store()
    stored = store.get(store.insert([make_item([3.0, 4.0, 0, 0, 0, 0, 0, 0])]).ids[0])
    assert stored.embedding[:2] == pytest.approx([0.6, 0.8])


@pytest.mark.parametrize(
    ("embedding", "message"),
    [
        ([1.0] * (DIM - 1), "expected 8 values, got 7"),
        ([0.0] * DIM, "zero vector"),
        ([float("nan")] + [1.0] * (DIM - 1), "NaN or infinite"),
        ([float("inf")] + [1.0] * (DIM - 1), "NaN or infinite"),
    ],
)
def test_bad_embeddings_are_refused_naming_the_item(make_store, make_item, embedding, message):
    store = make_store()
    good = make_item()
    with pytest.raises(InvalidInputError, match=message) as raised:
        store.insert([good, good.model_copy(update={"embedding": embedding})])
    assert raised.value.field == "items.1.embedding"
    assert store.list().total == 0  # the whole batch is refused, nothing half-stored


def test_another_encoder_is_a_conflict(make_store, make_item):
    store = make_store()
    store.insert([make_item()])
    with pytest.raises(ConflictError, match="encoder_id"):
        store.insert([make_item(encoder_id="other-encoder")])


def test_restart_rebuilds_the_index_from_sqlite(make_store, make_item):
    store = make_store(success_capacity=10, failure_capacity=10)
    ids = store.insert([make_item(success=i % 3 == 0) for i in range(12)]).ids
    store.advance_cycle()
    store.delete(ids[0])
    before = {b: sorted(store.indexes[b].rows.row_of) for b in ("success", "failure")}
    store.close()
    reopened = make_store(success_capacity=10, failure_capacity=10)
    assert {b: sorted(reopened.indexes[b].rows.row_of) for b in ("success", "failure")} == before
    assert reopened.cycle == 1 and reopened.encoder_id == "test-encoder"
    query = np.asarray([reopened.get(ids[1]).embedding], dtype=np.float32)
    assert reopened.search("failure", query, 1, RowFilter()).ids[0][0] == ids[1]


def test_a_smaller_capacity_at_restart_archives_the_oldest(make_store, make_item):
    store = make_store(success_capacity=10)
    ids = store.insert([make_item() for _ in range(6)]).ids
    store.close()
    reopened = make_store(success_capacity=4)
    assert sorted(reopened.indexes["success"].rows.row_of) == ids[2:]
    assert reopened.get(ids[0]).placement == "archived"


def test_the_store_refuses_another_dimension_or_encoder(make_store, make_item):
    make_store().insert([make_item()])
    with pytest.raises(ValueError, match="embedding_dim"):
        make_store(embedding_dim=16)
    with pytest.raises(ValueError, match="encoder_id"):
        make_store(encoder_id="something-else")


def test_float16_storage_keeps_retrieval(make_store, make_item):
    store = make_store(embedding_dtype="float16", success_capacity=50)
    rng = np.random.default_rng(3)
    ids = store.insert([make_item(rng.normal(size=DIM).tolist()) for _ in range(30)]).ids
    record = store.get(ids[7])
    assert np.linalg.norm(record.embedding) == pytest.approx(1.0, abs=1e-6)
    query = np.asarray([record.embedding], dtype=np.float32)
    assert store.search("success", query, 1, RowFilter()).ids[0][0] == ids[7]
    assert store.stats().embedding_compression_ratio == pytest.approx(224 * 224 * 3 / (DIM * 2))


def test_float16_store_answers_the_same_before_and_after_a_restart(make_store, make_item):
    settings = {"embedding_dtype": "float16", "success_capacity": 50}
    store = make_store(**settings)
    rng = np.random.default_rng(4)
    store.insert([make_item(rng.normal(size=DIM).tolist()) for _ in range(40)])
    queries = rng.normal(size=(6, DIM)).astype(np.float32)
    queries /= np.linalg.norm(queries, axis=1, keepdims=True)
    before = store.search("success", queries, 5, RowFilter())
    store.close()
    after = make_store(**settings).search("success", queries, 5, RowFilter())
    np.testing.assert_array_equal(before.ids, after.ids)
    np.testing.assert_allclose(before.similarities, after.similarities, rtol=0, atol=1e-6)


def test_delete_by_id_and_episode(make_store, make_item):
    store = make_store()
    ids = store.insert([make_item(episode_id="a"), make_item(episode_id="a"), make_item(episode_id="b")]).ids
    store.delete(ids[2])
    with pytest.raises(NotFoundError):
        store.delete(ids[2])
    assert store.delete_episode("a") == 2
    assert store.buffer_size("success") == 0
    with pytest.raises(NotFoundError):
        store.delete_episode("a")


def test_listing_pages_through_everything_in_order(make_store, make_item):
    store = make_store(success_capacity=100)
    ids = store.insert([make_item(task="mug" if i < 7 else "can") for i in range(10)]).ids
    seen, cursor = [], None
    while True:
        page = store.list(task="mug", limit=3, cursor=cursor)
        seen += [item.id for item in page.items]
        assert page.total == 7
        if page.next_cursor is None:
            break
        cursor = page.next_cursor
    assert seen == ids[:7]
    assert store.list(limit=1).items[0].embedding is None
    with pytest.raises(InvalidInputError, match="cursor"):
        store.list(cursor="abc")


def test_cycle_advance_with_expected_value(make_store):
    store = make_store()
    assert store.advance_cycle(expected_cycle=0) == 1
    with pytest.raises(ConflictError, match="expected_cycle"):
        store.advance_cycle(expected_cycle=0)


def test_stats_report_compression(make_store, make_item):
    store = make_store()
    store.insert([make_item()])
    stats = store.stats()
    assert stats.total == 1 and stats.buffers["success"].count == 1
    # 8 float32 + 4x7 float32 actions + 3 int32 tokens + 9 float32 state
    assert stats.bytes_per_experience == 8 * 4 + 28 * 4 + 3 * 4 + 9 * 4
    assert stats.raw_bytes_per_experience == 224 * 224 * 3 + 28 * 4 + 3 * 4 + 9 * 4
    assert stats.bytes_on_disk > 0


def test_ivf_store_evicts_and_rebuilds(make_store, make_item):
    store = make_store(index_kind="ivf", ivf_nlist=2, ivf_nprobe=2, success_capacity=90)
    rng = np.random.default_rng(5)
    ids = store.insert([make_item(rng.normal(size=DIM).tolist()) for _ in range(100)]).ids
    assert store.indexes["success"].trained and store.verify() == {}
    query = np.asarray([store.get(ids[50]).embedding], dtype=np.float32)
    assert store.search("success", query, 1, RowFilter()).ids[0][0] == ids[50]
    store.close()
    reopened = make_store(index_kind="ivf", ivf_nlist=2, ivf_nprobe=2, success_capacity=90)
    assert sorted(reopened.indexes["success"].rows.row_of) == ids[10:]


def test_new_episodes_insert_is_written_once_under_concurrency(make_store, make_item):
    store = make_store(success_capacity=100)
    store.insert([make_item(episode_id="old")])
    with pytest.raises(ConflictError, match="'old' is already stored"):
        store.insert([make_item(episode_id="fresh"), make_item(episode_id="old")], new_episodes=True)
    assert store.buffer_size("success") == 1  # nothing of the refused insert was stored
    outcomes: list[str] = []
    gate = threading.Barrier(6)

    def write() -> None:
        gate.wait()
        try:
            store.insert([make_item(episode_id="race", step_index=i) for i in range(3)], new_episodes=True)
            outcomes.append("stored")
        except ConflictError:
            outcomes.append("conflict")

    threads = [threading.Thread(target=write) for _ in range(6)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted(outcomes) == ["conflict"] * 5 + ["stored"]
    assert store.buffer_size("success") == 4
    store.insert([make_item(episode_id="race")])  # without the flag an episode may grow


@pytest.mark.parametrize(("setting", "synchronous"), [(None, 2), ("NORMAL", 1)])
def test_every_store_connection_commits_durably_in_wal_mode(make_store, setting, synchronous):
    """Read back from the store's own connections: WAL, and synchronous FULL (2) by default or NORMAL (1)
    where asked (safe with WAL: a crash loses at most the last commits, never the database); never OFF."""
    store = make_store() if setting is None else make_store(sqlite_synchronous=setting)
    with store.engine.connect() as first, store.engine.connect() as second:  # two pooled connections
        for connection in (first, second):
            assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert connection.exec_driver_sql("PRAGMA synchronous").scalar() == synchronous
